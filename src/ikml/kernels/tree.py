"""A fitted regression tree's prediction, compiled (numba), normalisation included.

scikit-learn's ``tree_.predict`` is slow for one row (a Python-level call, a float32 copy of
the input, a (B, n, 1) result): most of a one-target DTNR solve. The tree is a handful of
arrays (`scikit-learn's Tree structure`_): this walks them directly, with the same comparison
(the feature cast to float32, as the tree was fitted, against the float64 threshold), so the
leaf and therefore the prediction are the ones ``tree_.predict`` returns.

The walk takes at most the tree's ``max_depth`` steps: a loaded tree's children are checked to
come after their parents (`ikml.models.sklearn`), and the bound is the second guard, so that
arrays which still point in a circle raise a ValueError instead of looping forever.

.. _scikit-learn's Tree structure:
   https://scikit-learn.org/stable/auto_examples/tree/plot_unveil_tree_structure.html
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ikml.kernels import run_chunks, threads_for

__all__ = ["tree_arrays", "tree_predict"]


@njit(cache=True, nogil=True)
def _predict(x, left, right, feature, threshold, value, in_norm, out_norm, max_depth, out):
    """out (B, n) = value of the leaf of each standardised row of x (B, D), destandardised;
    ValueError for a walk longer than ``max_depth`` steps."""
    n_out = value.shape[1]
    xf = np.empty(x.shape[1], dtype=np.float32)  # the row standardised, as the tree was fitted
    for b in range(x.shape[0]):
        for f in range(x.shape[1]):
            xf[f] = np.float32((x[b, f] - in_norm[0, f]) / in_norm[1, f])
        node = 0
        depth = 0
        while left[node] >= 0:  # a leaf has no children (-1)
            if depth == max_depth:
                raise ValueError("decision tree walk exceeds the tree's max_depth (a cycle?)")
            node = left[node] if xf[feature[node]] <= threshold[node] else right[node]
            depth += 1
        for j in range(n_out):
            out[b, j] = value[node, j] * out_norm[1, j] + out_norm[0, j]


def tree_arrays(tree, in_mean, in_std, out_mean, out_std) -> tuple:
    """The kernel's arrays of a fitted sklearn ``tree_`` and the (mean, std) normalisations,
    then the walk's bound (the tree's ``max_depth``).

    The node fields are views into the tree's own node records, not copies: no extra memory
    for a paper-size tree (3M nodes), and the fields of a visited node share a cache line (a
    large tree is walked at memory latency)."""
    value = tree.value
    return (
        tree.children_left,
        tree.children_right,
        tree.feature,
        tree.threshold,
        value.reshape(value.shape[0], -1),
        np.ascontiguousarray(np.stack([in_mean, in_std]), dtype=np.float64),
        np.ascontiguousarray(np.stack([out_mean, out_std]), dtype=np.float64),
        np.int64(tree.max_depth),
    )


def tree_predict(x: np.ndarray, arrays: tuple) -> np.ndarray:
    """x (B, D) float64 features -> (B, n) float64: ``tree_.predict((x - in_mean) / in_std)``
    mapped back by ``* out_std + out_mean``; ``arrays`` from `tree_arrays`.

    Raises:
        ValueError: a walk longer than the tree's ``max_depth`` (inconsistent arrays)."""
    out = np.empty((x.shape[0], arrays[4].shape[1]), dtype=np.float64)
    n_threads = threads_for(x.shape[0])
    if n_threads <= 1:
        _predict(x, *arrays, out)
    else:
        run_chunks(lambda lo, hi: _predict(x[lo:hi], *arrays, out[lo:hi]), x.shape[0], n_threads)
    return out
