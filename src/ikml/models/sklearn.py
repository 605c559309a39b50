"""scikit-learn predictors: linear, polynomial, decision tree, nearest neighbours.

One adapter class wraps the multi-output scikit-learn regressors the configs build
(``conf/model/{linear,poly,tree,knn}.yaml``). The arrays cross to numpy only at this boundary.

Saved models are ``skops`` files, read as data: `ikml.models.skops_audit` audits a file before
anything is constructed and checks the fitted state after (the allowlist, the bounds).
"""

from __future__ import annotations

import json
import logging
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.files import write_content_addressed
from ikml.models.base import (
    INPUT_KINDS,
    Normalizer,
    PredictorBase,
    TrainData,
    check_input_kind,
    input_features,
    model_file,
)
from ikml.models.skops_audit import (
    MAX_POLY_DEGREE,
    SKOPS_ALLOWLIST,
    audit_skops,
    check_equal,
    check_estimator_type,
    check_fitted_arrays,
    type_name,
)
from ikml.options import option_float, option_int
from ikml.robot import Robot
from ikml.rows import INPUT_WIDTHS, POSE_FEATURE_COLUMNS

# the audit's public names stay importable from here, where they used to live
__all__ = ["SKOPS_ALLOWLIST", "PolynomialPredictor", "SklearnPredictor", "audit_skops"]

log = logging.getLogger(__name__)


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
    target that costs several times the prediction itself. Where the fitted model's
    public attributes allow it, the same arithmetic runs directly: a tree walked in compiled
    code (`ikml.kernels.tree`; ``tree_.predict``, the documented Cython tree, without numba), a
    linear model's ``coef_``/``intercept_``, and for nearest
    neighbours a scipy ``cKDTree`` over the fitted rows. Anything else calls ``predict``.
    Normalisation runs on numpy arrays too.
    """

    def __init__(
        self, estimator: Any, in_norm: Normalizer, out_norm: Normalizer, search_eps: float = 0.0
    ) -> None:
        self.in_mean, self.in_std = in_norm.mean.numpy(), in_norm.std.numpy()
        self.out_mean, self.out_std = out_norm.mean.numpy(), out_norm.std.numpy()
        self.neighbours = None  # (cKDTree, fitted y) of a nearest-neighbour model
        self.search_eps = float(search_eps)
        self.tree = None  # a tree's arrays, for the compiled walk (`ikml.kernels.tree`)
        self.predict = self._path(estimator)

    def _query(self, tree: Any, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest fitted rows of x (B, D): distances and indices (B, k) or (B,)."""
        from ikml import kernels

        workers = kernels.threads_for(x.shape[0])
        return tree.query(x, k=k, eps=self.search_eps, workers=workers)

    def _path(self, est: Any):
        from sklearn.linear_model import LinearRegression
        from sklearn.neighbors import KNeighborsRegressor
        from sklearn.tree import DecisionTreeRegressor

        if type(est) is DecisionTreeRegressor:
            tree = est.tree_
            from ikml import kernels

            if kernels.available():
                from ikml.kernels.tree import tree_arrays

                self.tree = tree_arrays(
                    tree, self.in_mean, self.in_std, self.out_mean, self.out_std
                )
            # the tree was fitted on float32 features (sklearn's DTYPE)
            return lambda x: tree.predict(np.ascontiguousarray(x, dtype=np.float32))[:, :, 0]
        if type(est) is LinearRegression:
            coef, icpt = est.coef_.T, est.intercept_
            return lambda x: x @ coef + icpt
        if type(est) is KNeighborsRegressor and est.weights in ("uniform", "distance"):
            from scipy.spatial import cKDTree

            fit_x, fit_y = np.asarray(est._fit_X, dtype=np.float64), np.asarray(est._y)
            tree = cKDTree(fit_x)
            self.neighbours = (tree, fit_y)
            k, distance = int(est.n_neighbors), est.weights == "distance"

            def knn(x: np.ndarray) -> np.ndarray:
                dist, idx = self._query(tree, x, k)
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

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """x (B, D) float64 features (positions [m], or pose features) -> q (B, n) [rad]."""
        if self.tree is not None:
            from ikml.kernels.tree import tree_predict

            x = np.ascontiguousarray(x, dtype=np.float64)
            return tree_predict(x, self.tree)
        y = self.predict((x - self.in_mean) / self.in_std)
        y = np.asarray(y, dtype=np.float64).reshape(x.shape[0], -1)
        return y * self.out_std + self.out_mean

    def many(self, x: np.ndarray, k: int) -> np.ndarray:
        """x (B, D) -> the joints of the k nearest fitted rows (B, k, n) [rad], nearest first
        (nearest-neighbour models only)."""
        tree, fit_y = self.neighbours
        _, idx = self._query(tree, (x - self.in_mean) / self.in_std, k)
        y = np.asarray(fit_y[idx.reshape(x.shape[0], k)], dtype=np.float64)
        return y * self.out_std + self.out_mean


class SklearnPredictor(PredictorBase):
    """Any scikit-learn regressor as a `Predictor`, with optional standardisation.

    Args:
        estimator: an unfitted multi-output regressor (or pipeline) from the config.
        name: the model's config name (``"tree"``), used in checkpoint paths and tables.
        kind: the family (``"sklearn"`` unless a config says otherwise).
        normalize_inputs: standardise the input features before fitting (off for nearest
            neighbours on positions, whose Euclidean metric is only physical in metres).
        normalize_outputs: standardise joint vectors before fitting.
        inputs: what it maps to joints (`ikml.models.base.INPUT_KINDS`): ``"position"``
            (B, 3) [m], or ``"pose"`` (B, 4, 4), learnt as position + 6-D rotation features.
        rot_scale_m: pose inputs: the metres a unit of the rotation features is worth
            (`ikml.models.base.pose_features`); it weighs orientation against position in a
            nearest-neighbour metric (standardised inputs cancel it).
        search_eps: nearest neighbours: an approximate search that returns rows within
            (1 + search_eps) times the exact k-th distance (scipy's ``cKDTree`` ``eps``), several
            times faster in 9 pose dimensions; 0 = exact.
    """

    def __init__(
        self,
        estimator: Any,
        name: str,
        kind: str = "sklearn",
        normalize_inputs: bool = True,
        normalize_outputs: bool = True,
        inputs: str = "position",
        rot_scale_m: float = 1.0,
        search_eps: float = 0.0,
    ) -> None:
        if not (hasattr(estimator, "fit") and hasattr(estimator, "predict")):
            raise ValueError(f"estimator must be a scikit-learn regressor, got {estimator!r}")
        check_estimator_type(estimator)
        self.estimator = estimator
        self.name = str(name)
        self.kind = str(kind)
        self.normalize_inputs = bool(normalize_inputs)
        self.normalize_outputs = bool(normalize_outputs)
        self.inputs = check_input_kind(inputs)
        self.rot_scale_m = option_float("rot_scale_m", rot_scale_m)
        if self.rot_scale_m <= 0:
            raise ValueError(f"rot_scale_m must be > 0, got {rot_scale_m}")
        self.search_eps = option_float("search_eps", search_eps)
        if self.search_eps < 0:
            raise ValueError(f"search_eps must be >= 0, got {search_eps}")
        self.in_norm: Normalizer | None = None
        self.out_norm: Normalizer | None = None
        self.meta: dict[str, Any] = {}
        self._walk = None  # the compiled tree walk (`kernel_net`), built on first use
        self._fast: _Fast | None = None  # the prediction path, built on first use

    def __repr__(self) -> str:
        return f"SklearnPredictor(name={self.name!r}, estimator={self.estimator!r})"

    def fit(self, data: TrainData, *, robot: Robot, **context: Any) -> dict[str, Any]:
        """Fit on the train split (float64); returns size facts (``tree_depth``, ...)."""
        targets = data.targets("train", self.inputs, robot)
        features = input_features(self.inputs, targets, self.rot_scale_m)
        self.in_norm = Normalizer.fit(features, self.normalize_inputs)
        self.out_norm = Normalizer.fit(data.q_train, self.normalize_outputs)
        self._fast = None
        x = self.in_norm.encode(features.to(torch.float64)).cpu().numpy()
        y = self.out_norm.encode(data.q_train.to(torch.float64)).cpu().numpy()
        log.info("fitting %s on %d rows", self.name, x.shape[0])
        self.estimator.fit(x, y)
        facts = _estimator_facts(self.estimator)
        log.info("fitted %s: %s", self.name, facts)
        return facts

    def predict(self, targets: Tensor) -> Tensor:
        """targets -> q (B, n) [rad], float64 on the targets' device: positions (B, 3) [m], or
        poses (B, 4, 4) for ``inputs="pose"``."""
        x = self._features(targets)
        return torch.from_numpy(self._fast(x)).to(targets.device)

    def host_predict(self, x: np.ndarray) -> np.ndarray:
        """Positions x (B, 3) float64 [m] -> q (B, n) float64 [rad] on numpy arrays (the
        host form of `ikml.solvers.predictor.PredictorSolver`); position predictors only."""
        if self.inputs != "position":
            raise ValueError(f"predictor {self.name!r} takes poses, not positions")
        if self._fast is None:
            self._features(torch.from_numpy(x[:1]))  # the fitted check; builds the fast path
        return self._fast(x)

    def kernel_net(self):
        """A position tree's compiled walk (`ikml.kernels.tree.TreeWalk`), for a refiner to run
        the prediction inside its own compiled call (`ikml.solvers.pipeline.Pipeline`: dtnr as
        one call); None for other models, pose inputs, an unfitted model or without numba."""
        if self.inputs != "position" or self.in_norm is None:
            return None
        if self._fast is None:  # the fitted check; builds the fast path
            self._features(torch.zeros((1, 3), dtype=torch.float64))
        if self._fast.tree is None:
            return None
        if self._walk is None or self._walk.arrays is not self._fast.tree:
            from ikml.kernels.tree import TreeWalk

            self._walk = TreeWalk(self._fast.tree)
        return self._walk

    def host_predict_many(self, x: np.ndarray, k: int | None = None) -> np.ndarray:
        """The k nearest training rows' joints (B, k, n) float64 [rad], nearest first, on numpy
        arrays (the host form of `ikml.solvers.predictor.PredictorSolver`; other models give
        their one prediction, k = 1): x float64 positions (B, 3) [m] for a position model,
        pose rows [R | p] (B, 3, 4) (or (B, 4, 4), or (B, 12) flattened) for a pose model; k
        defaults to the model's n_neighbors. The features of `predict_many`, without tensors
        (those were most of a one-target query)."""
        if type(x) is not np.ndarray or x.ndim not in (2, 3):
            raise ValueError(f"host_predict_many takes a numpy array (B, ...), got {type(x)}")
        rows = x.reshape(x.shape[0], -1)
        if rows.shape[1] not in INPUT_WIDTHS[self.inputs]:
            shapes = "(B, 3) positions" if self.inputs == "position" else "(B, 3, 4) pose rows"
            raise ValueError(f"a {self.inputs} model takes {shapes}, got {x.shape}")
        if self._fast is None:  # the fitted check; builds the fast path
            dummy = torch.eye(4, dtype=torch.float64)[None]
            self._features(dummy[:, :3, 3] if self.inputs == "position" else dummy)
        if self.inputs == "pose":
            feats = rows[:, list(POSE_FEATURE_COLUMNS)]  # a copy (fancy indexing)
            if self.rot_scale_m != 1.0:
                feats[:, 3:] *= self.rot_scale_m
        else:
            feats = rows
        if self._fast.neighbours is None:  # one prediction per target
            if k not in (None, 1):
                raise ValueError(
                    f"predictor {self.name!r} ({type(self.estimator).__name__}) makes one "
                    f"prediction per target, not k={k}; more candidates come from jitter "
                    "(n_samples with jitter_rad > 0)"
                )
            return self._fast(feats)[:, None]
        n_rows = self._fast.neighbours[1].shape[0]
        k = int(self.estimator.n_neighbors) if k is None else option_int("k", k, 1, n_rows)
        return self._fast.many(feats, k)

    def predict_many(self, targets: Tensor, k: int) -> Tensor:
        """targets -> the joints of the k nearest training rows (B, k, n) [rad], nearest first,
        float64 on the targets' device (nearest-neighbour models; others give one prediction
        per target and raise ValueError)."""
        x = self._features(targets)
        if self._fast.neighbours is None:
            raise ValueError(
                f"predictor {self.name!r} ({type(self.estimator).__name__}) makes one prediction "
                "per target; more candidates come from jitter (n_samples with jitter_rad > 0)"
            )
        k = option_int("k", k, 1, self._fast.neighbours[1].shape[0])
        return torch.from_numpy(self._fast.many(x, k)).to(targets.device)

    def _features(self, targets: Tensor) -> np.ndarray:
        """Targets -> their float64 feature rows (B, D) on the host; the fast path built."""
        if self.in_norm is None or self.out_norm is None:
            raise ValueError(f"predictor {self.name!r} is not fitted")
        x = input_features(self.inputs, targets, self.rot_scale_m)
        if self._fast is None:
            self._fast = _Fast(self.estimator, self.in_norm, self.out_norm, self.search_eps)
        return x.detach().to("cpu", torch.float64).numpy()

    def save(self, folder: Path) -> dict[str, Any]:
        import skops.io as sio

        if self.in_norm is None or self.out_norm is None:
            raise ValueError(f"predictor {self.name!r} is not fitted; nothing to save")

        def dump(tmp: Path) -> None:
            sio.dump(self.estimator, tmp)
            audit_skops(tmp)  # what cannot be loaded back is refused before it is committed

        name, digest = write_content_addressed(folder, "model", ".skops", dump)
        return {
            "file": name,
            "file_sha256": digest,
            "estimator": type_name(type(self.estimator)),
            "normalization": {"input": self.in_norm.to_dict(), "output": self.out_norm.to_dict()},
            "init": {
                "name": self.name,
                "kind": self.kind,
                "normalize_inputs": self.normalize_inputs,
                "normalize_outputs": self.normalize_outputs,
                "inputs": self.inputs,
                "rot_scale_m": self.rot_scale_m,
                "search_eps": self.search_eps,
            },
        }

    @classmethod
    def _restore(cls, estimator: Any, init: dict[str, Any]) -> SklearnPredictor:
        return cls(estimator, **init)

    @classmethod
    def load(cls, folder: Path, meta: dict[str, Any]) -> SklearnPredictor:
        """Restore from a checkpoint folder; the skops file is audited before anything is built.

        Raises:
            ValueError: naming the non-allowlisted type, or the inconsistent field.
        """
        import skops.io as sio

        file = model_file(folder, meta)
        try:
            trusted = audit_skops(file)
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"corrupt checkpoint {folder}: {file.name}: {exc}") from exc
        except ValueError as exc:
            raise ValueError(f"checkpoint {folder}: refusing to load: {exc}") from exc
        inputs = check_input_kind(meta["init"].get("inputs", "position"))
        try:
            norm = meta["normalization"]
            in_norm = Normalizer.from_dict(norm["input"], dim=INPUT_KINDS[inputs])
            out_norm = Normalizer.from_dict(norm["output"], dim=meta.get("dof"))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"corrupt checkpoint {folder}: bad normalization: {exc}") from exc
        estimator = sio.load(file, trusted=trusted)
        top = type_name(type(estimator))
        if meta.get("estimator", top) != top:
            raise ValueError(
                f"checkpoint {folder}: {file.name} holds a {top}, meta.json says "
                f"{meta.get('estimator')}"
            )
        try:
            check_fitted_arrays(estimator, out_norm.mean.shape[0], INPUT_KINDS[inputs])
            obj = cls._restore(estimator, dict(meta["init"]))
        except ValueError as exc:
            raise ValueError(f"checkpoint {folder}: {file.name}: {exc}") from exc
        obj.in_norm, obj.out_norm = in_norm, out_norm
        obj.meta = dict(meta)
        return obj


class PolynomialPredictor(SklearnPredictor):
    """Polynomial features of the (standardised) position + least squares, per joint.

    Args:
        degree: the polynomial degree (the paper's 8; Appendix 1 sweeps 4-10). Degree d on 3
            inputs has C(d + 3, 3) features (165 at d = 8).
        name: the model's config name.
        **options: the other `SklearnPredictor` options (``kind``, ``normalize_inputs``, ...).
    """

    def __init__(self, degree: int = 8, name: str = "poly", **options: Any) -> None:
        from sklearn.linear_model import LinearRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import PolynomialFeatures

        self.degree = option_int("degree", degree, 1, MAX_POLY_DEGREE)
        # the constant column comes from the intercept, so the features omit it
        estimator = make_pipeline(
            PolynomialFeatures(self.degree, include_bias=False), LinearRegression()
        )
        super().__init__(estimator, name, **options)

    def save(self, folder: Path) -> dict[str, Any]:
        out = super().save(folder)
        out["init"]["degree"] = self.degree
        return out

    @classmethod
    def _restore(cls, estimator: Any, init: dict[str, Any]) -> PolynomialPredictor:
        obj = cls(**init)
        degree = estimator.steps[0][1].degree
        check_equal(degree, obj.degree, "PolynomialFeatures.degree", "meta.json's init.degree")
        obj.estimator = estimator
        return obj
