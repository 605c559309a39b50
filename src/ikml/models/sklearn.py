"""scikit-learn predictors: linear, polynomial, decision tree, nearest neighbours.

One adapter class wraps any multi-output scikit-learn regressor built by the config
(``conf/model/{linear,poly,tree,knn}.yaml``). The arrays cross to numpy only at this boundary.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.io import atomic_path
from ikml.models.base import Normalizer, TrainData
from ikml.robot import Robot

__all__ = ["PolynomialPredictor", "SklearnPredictor"]

log = logging.getLogger(__name__)

_MODEL_FILE = "model.skops"
# Types a saved model may contain; anything else in a .skops file is refused at load time.
_TRUSTED_PREFIXES = ("sklearn.", "numpy.", "builtins.", "scipy.")


def _estimator_facts(est: Any) -> dict[str, Any]:
    """Size facts about a fitted estimator (tree depth and leaves, neighbours, features)."""
    facts: dict[str, Any] = {}
    final = est.steps[-1][1] if hasattr(est, "steps") else est
    if hasattr(final, "get_depth"):
        facts["tree_depth"] = int(final.get_depth())
        facts["tree_leaves"] = int(final.get_n_leaves())
    if hasattr(est, "steps"):
        for _, step in est.steps:
            if hasattr(step, "n_output_features_"):
                facts["n_features"] = int(step.n_output_features_)
    if hasattr(final, "n_neighbors"):
        facts["n_neighbors"] = int(final.n_neighbors)
    return facts


class _Fast:
    """Prediction on numpy arrays without scikit-learn's per-call overhead.

    ``estimator.predict`` validates its input, and nearest neighbours go through joblib: for one
    target that costs 20-500 µs, several times the prediction itself. Where the fitted model's
    public attributes allow it, the same arithmetic runs directly: a tree's ``tree_.predict``
    (the documented Cython tree), a linear model's ``coef_``/``intercept_``, and for nearest
    neighbours a scipy ``cKDTree`` over the fitted rows. Anything else calls ``predict``.
    Normalisation runs on numpy arrays too.
    """

    def __init__(self, estimator: Any, in_norm: Normalizer, out_norm: Normalizer) -> None:
        self.in_mean, self.in_std = in_norm.mean.numpy(), in_norm.std.numpy()
        self.out_mean, self.out_std = out_norm.mean.numpy(), out_norm.std.numpy()
        self.predict = self._path(estimator)

    @staticmethod
    def _path(est: Any):
        from sklearn.linear_model import LinearRegression
        from sklearn.neighbors import KNeighborsRegressor
        from sklearn.tree import DecisionTreeRegressor

        if type(est) is DecisionTreeRegressor:
            tree = est.tree_
            # the tree was fitted on float32 features (sklearn's DTYPE)
            return lambda x: tree.predict(np.ascontiguousarray(x, dtype=np.float32))[:, :, 0]
        if type(est) is LinearRegression:
            coef, icpt = est.coef_.T, est.intercept_
            return lambda x: x @ coef + icpt
        if type(est) is KNeighborsRegressor and est.weights in ("uniform", "distance"):
            from scipy.spatial import cKDTree

            fit_x, fit_y = np.asarray(est._fit_X, dtype=np.float64), np.asarray(est._y)
            tree = cKDTree(fit_x)
            k, distance = int(est.n_neighbors), est.weights == "distance"

            def knn(x: np.ndarray) -> np.ndarray:
                dist, idx = tree.query(x, k=k)
                if k == 1:
                    return fit_y[idx].reshape(x.shape[0], -1)
                ys = fit_y[idx]  # (B, k, n)
                if not distance:
                    return ys.mean(axis=1)
                # sklearn's rule: an exact match takes all the weight
                with np.errstate(divide="ignore"):
                    w = 1.0 / dist
                exact = ~np.isfinite(w)
                w = np.where(exact.any(axis=1, keepdims=True), exact.astype(float), w)
                return (w[..., None] * ys).sum(axis=1) / w.sum(axis=1, keepdims=True)

            return knn
        return est.predict

    def __call__(self, pos: np.ndarray) -> np.ndarray:
        """pos (B, 3) float64 [m] -> q (B, n) float64 [rad]."""
        y = self.predict((pos - self.in_mean) / self.in_std)
        y = np.asarray(y, dtype=np.float64).reshape(pos.shape[0], -1)
        return y * self.out_std + self.out_mean


class SklearnPredictor:
    """Any scikit-learn regressor as a `Predictor`, with optional standardisation.

    Args:
        estimator: an unfitted multi-output regressor (or pipeline) from the config.
        name: the model's config name (``"tree"``), used in checkpoint paths and tables.
        kind: the family (``"sklearn"`` unless a config says otherwise).
        normalize_inputs: standardise positions before fitting (off for nearest neighbours,
            whose Euclidean metric is only physical in metres).
        normalize_outputs: standardise joint vectors before fitting.
    """

    def __init__(
        self,
        estimator: Any,
        name: str,
        kind: str = "sklearn",
        normalize_inputs: bool = True,
        normalize_outputs: bool = True,
    ) -> None:
        if not (hasattr(estimator, "fit") and hasattr(estimator, "predict")):
            raise ValueError(f"estimator must be a scikit-learn regressor, got {estimator!r}")
        self.estimator = estimator
        self.name = str(name)
        self.kind = str(kind)
        self.normalize_inputs = bool(normalize_inputs)
        self.normalize_outputs = bool(normalize_outputs)
        self.in_norm: Normalizer | None = None
        self.out_norm: Normalizer | None = None
        self.meta: dict[str, Any] = {}
        self._fast: _Fast | None = None  # the prediction path, built on first use

    def __repr__(self) -> str:
        return f"SklearnPredictor(name={self.name!r}, estimator={self.estimator!r})"

    def fit(self, data: TrainData, *, robot: Robot, **context: Any) -> dict[str, Any]:
        """Fit on the train split (float64); returns size facts (``tree_depth``, ...)."""
        self.in_norm = Normalizer.fit(data.pos_train, self.normalize_inputs)
        self.out_norm = Normalizer.fit(data.q_train, self.normalize_outputs)
        self._fast = None
        x = self.in_norm.encode(data.pos_train.to(torch.float64)).cpu().numpy()
        y = self.out_norm.encode(data.q_train.to(torch.float64)).cpu().numpy()
        log.info("fitting %s on %d rows", self.name, x.shape[0])
        self.estimator.fit(x, y)
        facts = _estimator_facts(self.estimator)
        log.info("fitted %s: %s", self.name, facts)
        return facts

    def predict(self, pos: Tensor) -> Tensor:
        """pos (B, 3) [m] -> q (B, n) [rad], float64 on pos's device."""
        if self.in_norm is None or self.out_norm is None:
            raise ValueError(f"predictor {self.name!r} is not fitted")
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ValueError(f"pos must be (B, 3) [m], got {tuple(pos.shape)}")
        if self._fast is None:
            self._fast = _Fast(self.estimator, self.in_norm, self.out_norm)
        y = self._fast(pos.detach().to("cpu", torch.float64).numpy())
        return torch.from_numpy(y).to(pos.device)

    def save(self, folder: Path) -> dict[str, Any]:
        import skops.io as sio

        if self.in_norm is None or self.out_norm is None:
            raise ValueError(f"predictor {self.name!r} is not fitted; nothing to save")
        with atomic_path(Path(folder) / _MODEL_FILE) as tmp:
            sio.dump(self.estimator, tmp)
        return {
            "file": _MODEL_FILE,
            "normalization": {"input": self.in_norm.to_dict(), "output": self.out_norm.to_dict()},
            "init": {
                "name": self.name,
                "kind": self.kind,
                "normalize_inputs": self.normalize_inputs,
                "normalize_outputs": self.normalize_outputs,
            },
        }

    @classmethod
    def _restore(cls, estimator: Any, init: dict[str, Any]) -> SklearnPredictor:
        return cls(estimator, **init)

    @classmethod
    def load(cls, folder: Path, meta: dict[str, Any]) -> SklearnPredictor:
        import skops.io as sio

        file = Path(folder) / meta.get("file", _MODEL_FILE)
        if not file.is_file():
            raise ValueError(
                f"checkpoint {folder} has meta.json but no {file.name}; retrain it "
                f"with `python -m ikml.train model={meta.get('name')}`"
            )
        untrusted = sio.get_untrusted_types(file=file)
        bad = [t for t in untrusted if not t.startswith(_TRUSTED_PREFIXES)]
        if bad:
            raise ValueError(f"checkpoint {file} contains untrusted types {bad}; refusing to load")
        estimator = sio.load(file, trusted=untrusted)
        obj = cls._restore(estimator, dict(meta["init"]))
        norm = meta["normalization"]
        obj.in_norm = Normalizer.from_dict(norm["input"])
        obj.out_norm = Normalizer.from_dict(norm["output"])
        obj.meta = dict(meta)
        return obj


class PolynomialPredictor(SklearnPredictor):
    """Polynomial features of the (standardised) position + least squares, per joint.

    Args:
        degree: the polynomial degree (the paper's 8; Appendix 1 sweeps 4-10). Degree d on 3
            inputs has C(d + 3, 3) features (165 at d = 8).
        name, normalize_inputs, normalize_outputs: as `SklearnPredictor`.
    """

    def __init__(
        self,
        degree: int = 8,
        name: str = "poly",
        kind: str = "sklearn",
        normalize_inputs: bool = True,
        normalize_outputs: bool = True,
    ) -> None:
        from sklearn.linear_model import LinearRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import PolynomialFeatures

        if int(degree) < 1:
            raise ValueError(f"degree must be >= 1, got {degree}")
        self.degree = int(degree)
        # the constant column comes from the intercept, so the features omit it
        estimator = make_pipeline(
            PolynomialFeatures(self.degree, include_bias=False), LinearRegression()
        )
        super().__init__(estimator, name, kind, normalize_inputs, normalize_outputs)

    def save(self, folder: Path) -> dict[str, Any]:
        out = super().save(folder)
        out["init"]["degree"] = self.degree
        return out

    @classmethod
    def _restore(cls, estimator: Any, init: dict[str, Any]) -> PolynomialPredictor:
        obj = cls(**init)
        obj.estimator = estimator
        return obj
