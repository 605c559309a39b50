"""The trust side of the scikit-learn checkpoints: what a ``skops`` file may hold, checked
before anything is constructed, and the fitted state sklearn's C code follows unchecked,
checked after.

Saved models are ``skops`` files, read as data: before anything is constructed, every type and
node kind in the file must be on `SKOPS_ALLOWLIST` for its top-level estimator (exact names, not
module prefixes), and the uncompressed size is bounded (`audit_skops`). After loading, the index
arrays sklearn walks without bounds checks (tree nodes, KD-tree indices) and the shapes it
allocates from (neighbour counts, coefficients, polynomial features) are checked against each
other and the checkpoint's input kind and dof, and every fitted float array must be finite
(`check_fitted_arrays`). Trusting another estimator is a code change: add its exact types to
`SKOPS_ALLOWLIST` and the check of its fitted state to `FITTED_CHECKS`.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ikml.options import option_int

__all__ = [
    "FITTED_CHECKS",
    "MAX_POLY_DEGREE",
    "SKOPS_ALLOWLIST",
    "audit_skops",
    "check_equal",
    "check_estimator_type",
    "check_fitted_arrays",
    "type_name",
]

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
MAX_POLY_DEGREE = 20  # C(23, 3) = 1771 features; the paper sweeps 4-10


def type_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def check_estimator_type(estimator: Any) -> None:
    """ValueError unless the estimator (and a pipeline's steps) can be saved and loaded back."""
    top = type_name(type(estimator))
    allowed = SKOPS_ALLOWLIST.get(top)
    if allowed is None:
        raise ValueError(
            f"estimator {top} is not on ikml's skops allowlist (known: {sorted(SKOPS_ALLOWLIST)}); "
            "add its exact types to ikml.models.skops_audit.SKOPS_ALLOWLIST to trust it"
        )
    for _, step in getattr(estimator, "steps", []):
        if type_name(type(step)) not in allowed:
            raise ValueError(f"pipeline step {type_name(type(step))} is not allowlisted for {top}")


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
    ``kinds`` ("f" real float, finite everywhere; "i" signed integer); ValueError naming
    ``field`` otherwise. A NaN coefficient or leaf value passes every shape check and makes
    every prediction NaN."""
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
    if value.dtype.kind == "f":
        bad = ~np.isfinite(value)
        if bad.any():
            at = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{field} must be finite, got {value[at]!r} at {at}")
    return value


def check_equal(value: Any, expected: Any, field: str, source: str) -> None:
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
    check_equal(int(tree.n_features), n_in, "tree_.n_features", "the input kind")
    check_equal(int(tree.n_outputs), n_out, "tree_.n_outputs", "the robot's dof")
    check_equal(getattr(est, "n_features_in_", None), n_in, "n_features_in_", "the input kind")
    check_equal(getattr(est, "n_outputs_", None), n_out, "n_outputs_", "the robot's dof")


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
    check_equal(getattr(est, "n_samples_fit_", None), m, "n_samples_fit_", "_fit_X's row count")
    check_equal(getattr(est, "n_features_in_", None), n_in, "n_features_in_", "the input kind")
    option_int("n_neighbors", getattr(est, "n_neighbors", None), 1, min(m, _MAX_NEIGHBORS))
    if getattr(est, "weights", None) not in ("uniform", "distance"):
        raise ValueError(f"weights must be 'uniform' or 'distance', got {_describe(est.weights)}")
    # the fast path searches a Euclidean cKDTree, whatever the file says
    check_equal(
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
    check_equal(getattr(est, "n_features_in_", None), n_in, "n_features_in_", "the input kind")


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
    degree = option_int("PolynomialFeatures.degree", poly.degree, 1, MAX_POLY_DEGREE)
    flags = {}
    for flag in ("interaction_only", "include_bias"):
        flags[flag] = getattr(poly, flag, None)
        if not isinstance(flags[flag], bool):
            raise ValueError(f"PolynomialFeatures.{flag} must be a bool, got {flags[flag]!r}")
    if getattr(poly, "order", None) not in ("C", "F"):
        raise ValueError(f"PolynomialFeatures.order must be 'C' or 'F', got {poly.order!r}")
    fitted = PolynomialFeatures(degree, order=poly.order, **flags).fit(np.zeros((1, n_in)))
    for attr, expected in vars(fitted).items():  # whatever this sklearn's fit sets
        check_equal(
            getattr(poly, attr, None),
            expected,
            f"PolynomialFeatures.{attr}",
            f"degree {degree} on {n_in} inputs",
        )
    _check_linear(linear, fitted.n_output_features_, n_out)


# allowlisted top-level estimator type -> the check of its fitted state; a load runs it
FITTED_CHECKS = {
    _LINEAR: _check_linear,
    "sklearn.pipeline.Pipeline": _check_polynomial,
    "sklearn.tree._classes.DecisionTreeRegressor": _check_tree,
    "sklearn.neighbors._regression.KNeighborsRegressor": _check_neighbours,
}


def check_fitted_arrays(estimator: Any, n_out: int, n_in: int = 3) -> None:
    """The fitted state sklearn's C code (and ikml's fast paths) follow unchecked must agree
    with itself and with the checkpoint: ``n_in`` features (3 for positions, 9 for poses),
    ``n_out`` joints. ValueError naming the field otherwise."""
    FITTED_CHECKS[type_name(type(estimator))](estimator, n_in, n_out)
