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

from typing import NamedTuple

import numpy as np

from ikml.kernels import run_chunks, threads_for
from ikml.kernels.chain import _tree_predict, _tree_seeded_range, no_collisions
from ikml.kernels.codes import KIND_POS
from ikml.rows import KIND_CODES, POSITION_COLUMNS

__all__ = ["TreeWalk", "tree_arrays", "tree_predict"]

_NONE = no_collisions()
# the tree reads positions: their columns of the other kinds' rows
_POSITION_COLS = {KIND_CODES[k]: list(c) for k, c in POSITION_COLUMNS.items() if k != "position"}


class TreeWalk(NamedTuple):
    """A fitted tree in compiled form (`tree_arrays`), for a refiner to run inside its own
    compiled call (`bind_seeded`, the `ikml.solvers.protocol.SeedNet` entry)."""

    arrays: tuple

    def bind_seeded(
        self, n_use: int, hand_on: int, q_bounds: np.ndarray, rank_weight: float, args,
        score_offset: int = -1,
    ):  # fmt: skip
        """`ikml.kernels.newton.bind_seeded` of a tree: its one prediction per target (n_use =
        hand_on = 1; rank_weight and score_offset unused) refined in one compiled call."""
        from ikml.kernels.newton import SeededCall, seeded_chain

        a = args  # `ikml.kernels.newton.RefineArgs`
        ints = np.array([a.kind, a.max_iters, a.group, a.group_iters], dtype=np.int64)
        return SeededCall(
            _tree_seeded_range, (*self.arrays, q_bounds, ints), seeded_chain(a),
            a.collisions or _NONE, a.limits.shape[0],
            None if a.kind == KIND_POS else _POSITION_COLS[a.kind],
        )  # fmt: skip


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
        _tree_predict(x, *arrays, out)
    else:
        run_chunks(
            lambda lo, hi: _tree_predict(x[lo:hi], *arrays, out[lo:hi]), x.shape[0], n_threads
        )
    return out
