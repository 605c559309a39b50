"""A fitted decision tree's first layers (paper Fig. 20)."""

from __future__ import annotations

from typing import Any

from ikml.figures.canvas import new_figure

__all__ = ["plot_tree_layers"]


def plot_tree_layers(predictor: Any, layers: int = 3):
    """The first ``layers`` layers of a tree predictor's fitted tree, or None when the predictor
    holds no tree (a linear model, a net).

    Args:
        predictor: a `ikml.models.sklearn.SklearnPredictor` (or any object with an
            ``estimator``, optionally a scikit-learn Pipeline ending in a tree).
        layers: layers to draw (the paper shows 3).
    """
    from sklearn.tree import plot_tree

    est = getattr(predictor, "estimator", None)
    est = est.steps[-1][1] if hasattr(est, "steps") else est
    if not hasattr(est, "tree_"):
        return None
    scaled = bool(getattr(predictor, "normalize_inputs", False))
    fig = new_figure((12, 5))
    names = ["x (std.)", "y (std.)", "z (std.)"] if scaled else ["x [m]", "y [m]", "z [m]"]
    plot_tree(
        est,
        max_depth=layers - 1,
        feature_names=names,
        filled=True,
        fontsize=6,
        ax=fig.add_subplot(),
        impurity=False,
        precision=2,
    )
    fig.suptitle(f"decision tree, first {layers} layers (depth {est.get_depth()})")
    return fig
