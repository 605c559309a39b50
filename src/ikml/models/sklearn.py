"""scikit-learn predictors: linear, polynomial, decision tree, nearest neighbours.

One adapter class wraps the multi-output scikit-learn regressors the configs build
(``conf/model/{linear,poly,tree,knn}.yaml``). The arrays cross to numpy only at this boundary.

Saved models are ``skops`` files, read as data: before anything is constructed, every type and
node kind in the file must be on `SKOPS_ALLOWLIST` for its top-level estimator (exact names, not
module prefixes), and the uncompressed size is bounded. After loading, the index arrays sklearn
walks without bounds checks (tree nodes, KD-tree indices) and the shapes it allocates from
(neighbour counts, coefficients, polynomial features) are checked against each other and the
checkpoint's input kind and dof. Trusting another estimator is a code change: add its exact types
to `SKOPS_ALLOWLIST` and the check of its fitted state to `_FITTED_CHECKS`.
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
    TrainData,
    check_input_kind,
    input_features,
    model_file,
)
from ikml.options import option_float, option_int
from ikml.robot import Robot

__all__ = ["SKOPS_ALLOWLIST", "PolynomialPredictor", "SklearnPredictor", "audit_skops"]

log = logging.getLogger(__name__)

_CONTAINERS = frozenset(
    {"builtins.dict", "builtins.list", "builtins.str", "builtins.tuple", "numpy.ndarray"}
)
_LINEAR = "sklearn.linear_model._base.LinearRegression"
# top-level estimator type -> the exact types its skops file may hold (containers aside)
SKOPS_ALLOWLIST: dict[str, frozenset[str]] = {
    _LINEAR: frozenset({_LINEAR}),
    "sklearn.pipeline.Pipeline": frozenset(
        {
            "sklearn.pipeline.Pipeline",
            "sklearn.preprocessing._polynomial.PolynomialFeatures",
            _LINEAR,
        }
    ),
    "sklearn.tree._classes.DecisionTreeRegressor": frozenset(
        {"sklearn.tree._classes.DecisionTreeRegressor", "sklearn.tree._tree.Tree"}
    ),
    "sklearn.neighbors._regression.KNeighborsRegressor": frozenset(
        {
            "sklearn.neighbors._regression.KNeighborsRegressor",
            "sklearn.neighbors._kd_tree.KDTree",
            "sklearn.neighbors._ball_tree.BallTree",
            "sklearn.metrics._dist_metrics.EuclideanDistance64",
        }
    ),
}
# skops node kinds that only rebuild containers, arrays and allowlisted objects; no node that
# calls a function, a method or a partial is ever needed by these estimators
_SKOPS_LOADERS = frozenset(
    {
        "DictNode",
        "ListNode",
        "TupleNode",
        "JsonNode",
        "NdArrayNode",
        "ObjectNode",
        "TreeNode",
        "TypeNode",
        "CachedNode",
    }
)
_MAX_UNCOMPRESSED_BYTES = 4 << 30  # ~10x a full-depth tree on the paper's 1.6M training rows
_MAX_POLY_DEGREE = 20  # C(23, 3) = 1771 features; the paper sweeps 4-10


def _type_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _check_estimator_type(estimator: Any) -> None:
    """ValueError unless the estimator (and a pipeline's steps) can be saved and loaded back."""
    top = _type_name(type(estimator))
    allowed = SKOPS_ALLOWLIST.get(top)
    if allowed is None:
        raise ValueError(
            f"estimator {top} is not on ikml's skops allowlist (known: {sorted(SKOPS_ALLOWLIST)}); "
            "add its exact types to ikml.models.sklearn.SKOPS_ALLOWLIST to trust it"
        )
    for _, step in getattr(estimator, "steps", []):
        if _type_name(type(step)) not in allowed:
            raise ValueError(f"pipeline step {_type_name(type(step))} is not allowlisted for {top}")


def _schema_types(node: Any, types: set[str], loaders: set[str]) -> None:
    if isinstance(node, dict):
        if "__class__" in node and "__module__" in node:
            types.add(f"{node['__module__']}.{node['__class__']}")
        if "__loader__" in node:
            loaders.add(str(node["__loader__"]))
        for value in node.values():
            _schema_types(value, types, loaders)
    elif isinstance(node, list):
        for value in node:
            _schema_types(value, types, loaders)


def audit_skops(file: Path) -> list[str]:
    """Check a skops file against `SKOPS_ALLOWLIST` without constructing anything.

    Every type named anywhere in its schema (including the ones skops trusts by default) must be
    allowlisted for the file's top-level estimator, and so must every type skops'
    ``get_untrusted_types`` reports. Returns the latter, to pass to ``skops.io.load``.

    Raises:
        ValueError: naming the first types or node kinds that are not allowlisted.
    """
    import skops.io as sio

    with zipfile.ZipFile(file) as zf:
        size = sum(info.file_size for info in zf.infolist())
        if size > _MAX_UNCOMPRESSED_BYTES:
            raise ValueError(
                f"{file.name} unpacks to {size:,} bytes, over the {_MAX_UNCOMPRESSED_BYTES:,} limit"
            )
        schema = json.loads(zf.read("schema.json"))
    if not isinstance(schema, dict):
        raise ValueError(f"{file.name}: schema.json is not an object")
    top = f"{schema.get('__module__')}.{schema.get('__class__')}"
    allowed = SKOPS_ALLOWLIST.get(top)
    if allowed is None:
        raise ValueError(f"{file.name}: top-level type {top} is not an allowlisted estimator")
    types: set[str] = set()
    loaders: set[str] = set()
    _schema_types(schema, types, loaders)
    untrusted = set(sio.get_untrusted_types(file=file))
    bad = sorted((types | untrusted) - allowed - _CONTAINERS)
    if bad:
        raise ValueError(f"{file.name} contains types not allowlisted for {top}: {bad}")
    bad_loaders = sorted(loaders - _SKOPS_LOADERS)
    if bad_loaders:
        raise ValueError(f"{file.name} contains skops node kinds {bad_loaders}; refusing them")
    return sorted(untrusted)


_MAX_NEIGHBORS = 1024  # each neighbour costs B x dof floats per call; 1 is what ikml trains


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {value.shape}"
    return f"{type(value).__name__} {value!r}"[:120]


def _array(value: Any, field: str, shape: tuple[int | None, ...], kinds: str) -> np.ndarray:
    """``value`` if it is an ndarray of ``shape`` (None: any length) whose dtype kind is in
    ``kinds`` ("f" float, "i" signed integer); ValueError naming ``field`` otherwise."""
    ok = (
        isinstance(value, np.ndarray)
        and value.dtype.kind in kinds
        and value.ndim == len(shape)
        and all(want is None or want == got for want, got in zip(shape, value.shape, strict=True))
    )
    if not ok:
        want = ", ".join("M" if n is None else str(n) for n in shape)
        raise ValueError(
            f"{field} must be a {'float' if kinds == 'f' else 'integer'} array of shape "
            f"({want}), got {_describe(value)}"
        )
    return value


def _equal(value: Any, expected: Any, field: str, source: str) -> None:
    """ValueError naming ``field`` unless ``value`` is ``expected`` (same type and value);
    ``source`` says where the expected value comes from."""
    if type(value) is not type(expected) or value != expected:
        raise ValueError(f"{field} is {_describe(value)}, expected {expected!r} ({source})")


def _check_tree(est: Any, n_in: int, n_out: int) -> None:
    """A decision tree's node arrays (sklearn's Cython walk and `ikml.kernels.tree` follow them
    unchecked): every child comes after its node, so no walk can loop, and every index fits."""
    tree = est.tree_
    n = option_int("tree_.node_count", int(tree.node_count), 1, 1 << 40)
    left = _array(tree.children_left, "tree_.children_left", (n,), "i")
    right = _array(tree.children_right, "tree_.children_right", (n,), "i")
    feature = _array(tree.feature, "tree_.feature", (n,), "i")
    _array(tree.threshold, "tree_.threshold", (n,), "f")
    _array(tree.value, "tree_.value", (n, n_out, 1), "f")
    leaf = left == -1
    if ((right == -1) != leaf).any():
        node = int(np.argmax((right == -1) != leaf))
        raise ValueError(f"decision tree node {node} has one child (tree_.children_right)")
    node_ids = np.arange(n)
    for field, child in (("children_left", left), ("children_right", right)):
        bad = ~leaf & ((child <= node_ids) | (child >= n))
        if bad.any():
            node = int(np.argmax(bad))
            raise ValueError(
                f"decision tree tree_.{field}[{node}] = {int(child[node])} is out of range: a "
                f"child must come after its node and before node_count ({n})"
            )
    parents = np.bincount(np.concatenate([left[~leaf], right[~leaf]]), minlength=n)
    if parents[0] != 0 or (parents[1:] != 1).any():
        raise ValueError("decision tree: every node but the root must have exactly one parent")
    bad = ~leaf & ((feature < 0) | (feature >= n_in))
    if bad.any():
        raise ValueError(f"decision tree tree_.feature indices out of range [0, {n_in})")
    option_int("tree_.max_depth", int(tree.max_depth), 0, n - 1)
    _equal(int(tree.n_features), n_in, "tree_.n_features", "the input kind")
    _equal(int(tree.n_outputs), n_out, "tree_.n_outputs", "the robot's dof")
    _equal(getattr(est, "n_features_in_", None), n_in, "n_features_in_", "the input kind")
    _equal(getattr(est, "n_outputs_", None), n_out, "n_outputs_", "the robot's dof")


def _check_neighbours(est: Any, n_in: int, n_out: int) -> None:
    """A nearest-neighbour model: the fitted rows and their joints agree in length and width,
    the neighbour count fits them, and the search index points inside them."""
    fit_x = _array(getattr(est, "_fit_X", None), "_fit_X", (None, n_in), "f")
    m = fit_x.shape[0]
    if m == 0:
        raise ValueError("_fit_X holds no rows")
    fit_y = _array(getattr(est, "_y", None), "_y", (None, n_out), "f")
    if fit_y.shape[0] != m:
        raise ValueError(f"_fit_X has {m} rows and _y {fit_y.shape[0]}: one target row each")
    _equal(getattr(est, "n_samples_fit_", None), m, "n_samples_fit_", "_fit_X's row count")
    _equal(getattr(est, "n_features_in_", None), n_in, "n_features_in_", "the input kind")
    option_int("n_neighbors", getattr(est, "n_neighbors", None), 1, min(m, _MAX_NEIGHBORS))
    if getattr(est, "weights", None) not in ("uniform", "distance"):
        raise ValueError(f"weights must be 'uniform' or 'distance', got {_describe(est.weights)}")
    # the fast path searches a Euclidean cKDTree, whatever the file says
    _equal(
        getattr(est, "effective_metric_", None), "euclidean", "effective_metric_", "ikml's search"
    )
    method = getattr(est, "_fit_method", None)
    if method not in ("kd_tree", "ball_tree", "brute"):
        raise ValueError(f"_fit_method must be kd_tree, ball_tree or brute, got {method!r}")
    index = getattr(est, "_tree", None)
    if method == "brute":
        return
    if not hasattr(index, "get_arrays"):
        raise ValueError(f"_tree must be the {method} index, got {_describe(index)}")
    data, idx, node_data, _ = index.get_arrays()
    _array(data, "_tree data", (m, n_in), "f")
    _array(idx, "_tree idx_array", (m,), "i")
    starts, ends = node_data["idx_start"], node_data["idx_end"]
    ok = bool(((idx >= 0) & (idx < m)).all()) and bool(
        ((starts >= 0) & (starts <= ends) & (ends <= m)).all()
    )
    if not ok:
        raise ValueError("neighbour index arrays are inconsistent (indices out of range)")


def _check_linear(est: Any, n_in: int, n_out: int) -> None:
    """A least-squares fit: coefficients (n_out, n_in) and intercepts (n_out,)."""
    _array(getattr(est, "coef_", None), "coef_", (n_out, n_in), "f")
    _array(getattr(est, "intercept_", None), "intercept_", (n_out,), "f")
    _equal(getattr(est, "n_features_in_", None), n_in, "n_features_in_", "the input kind")


def _check_polynomial(est: Any, n_in: int, n_out: int) -> None:
    """Polynomial features then least squares: the features' fitted state is the one fitting
    its degree gives (it sizes the (B, features) array transform allocates), and the
    coefficients match the feature count."""
    from sklearn.linear_model import LinearRegression
    from sklearn.preprocessing import PolynomialFeatures

    steps = [step for _, step in est.steps]
    if [type(s) for s in steps] != [PolynomialFeatures, LinearRegression]:
        raise ValueError(
            f"pipeline steps must be [PolynomialFeatures, LinearRegression], got "
            f"{[type(s).__name__ for s in steps]}"
        )
    poly, linear = steps
    degree = option_int("PolynomialFeatures.degree", poly.degree, 1, _MAX_POLY_DEGREE)
    flags = {}
    for flag in ("interaction_only", "include_bias"):
        flags[flag] = getattr(poly, flag, None)
        if not isinstance(flags[flag], bool):
            raise ValueError(f"PolynomialFeatures.{flag} must be a bool, got {flags[flag]!r}")
    if getattr(poly, "order", None) not in ("C", "F"):
        raise ValueError(f"PolynomialFeatures.order must be 'C' or 'F', got {poly.order!r}")
    fitted = PolynomialFeatures(degree, order=poly.order, **flags).fit(np.zeros((1, n_in)))
    for attr, expected in vars(fitted).items():  # whatever this sklearn's fit sets
        _equal(
            getattr(poly, attr, None),
            expected,
            f"PolynomialFeatures.{attr}",
            f"degree {degree} on {n_in} inputs",
        )
    _check_linear(linear, fitted.n_output_features_, n_out)


# allowlisted top-level estimator type -> the check of its fitted state; a load runs it
_FITTED_CHECKS = {
    _LINEAR: _check_linear,
    "sklearn.pipeline.Pipeline": _check_polynomial,
    "sklearn.tree._classes.DecisionTreeRegressor": _check_tree,
    "sklearn.neighbors._regression.KNeighborsRegressor": _check_neighbours,
}


def _check_fitted_arrays(estimator: Any, n_out: int, n_in: int = 3) -> None:
    """The fitted state sklearn's C code (and ikml's fast paths) follow unchecked must agree
    with itself and with the checkpoint: ``n_in`` features (3 for positions, 9 for poses),
    ``n_out`` joints. ValueError naming the field otherwise."""
    _FITTED_CHECKS[_type_name(type(estimator))](estimator, n_in, n_out)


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


# host rows of each input kind: (B, 3) positions; (B, 12) or (B, 16) flattened pose rows
_HOST_WIDTHS = {"position": (3,), "pose": (12, 16)}
# pose rows [R | p] flattened: the position, then R's first two columns (`pose_features`)
_POSE_COLS = [3, 7, 11, 0, 4, 8, 1, 5, 9]


class SklearnPredictor:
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
        _check_estimator_type(estimator)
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
        if rows.shape[1] not in _HOST_WIDTHS[self.inputs]:
            shapes = "(B, 3) positions" if self.inputs == "position" else "(B, 3, 4) pose rows"
            raise ValueError(f"a {self.inputs} model takes {shapes}, got {x.shape}")
        if self._fast is None:  # the fitted check; builds the fast path
            dummy = torch.eye(4, dtype=torch.float64)[None]
            self._features(dummy[:, :3, 3] if self.inputs == "position" else dummy)
        if self.inputs == "pose":
            feats = rows[:, _POSE_COLS]  # a copy: position, then the rotation's first columns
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
            "estimator": _type_name(type(self.estimator)),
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
        top = _type_name(type(estimator))
        if meta.get("estimator", top) != top:
            raise ValueError(
                f"checkpoint {folder}: {file.name} holds a {top}, meta.json says "
                f"{meta.get('estimator')}"
            )
        try:
            _check_fitted_arrays(estimator, out_norm.mean.shape[0], INPUT_KINDS[inputs])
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

        self.degree = option_int("degree", degree, 1, _MAX_POLY_DEGREE)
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
        _equal(degree, obj.degree, "PolynomialFeatures.degree", "meta.json's init.degree")
        obj.estimator = estimator
        return obj
