"""Figures (`ikml.figures.canvas`: matplotlib Agg figures, no pyplot state; matplotlib is imported
only when drawing): workspace and sampling (Figs. 2-3), convergence bands, the arm in a solved
pose, the decision tree's first layers, the tuning graphs."""

from ikml.figures.workspace import plot_sampling, plot_task_space

__all__ = ["plot_sampling", "plot_task_space"]
