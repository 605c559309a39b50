"""Figures (matplotlib Agg canvas, no pyplot state); matplotlib is imported only when drawing."""

from ikml.viz.workspace import plot_sampling, plot_task_space

__all__ = ["plot_sampling", "plot_task_space"]
