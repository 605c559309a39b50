"""Where every figure starts and ends: a bare `matplotlib.figure.Figure` on an Agg canvas
(nothing touches pyplot's global state or the user's backend), as PNG bytes or a PNG file
written atomically. matplotlib is imported only when a figure is drawn."""

from __future__ import annotations

import io
from pathlib import Path

from ikml.files import atomic_path

__all__ = ["new_figure", "png_bytes", "save_png"]


def new_figure(figsize: tuple[float, float]):
    """A Figure of ``figsize`` inches with constrained layout, on its own Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig, dpi: int = 110) -> bytes:
    """The figure as PNG bytes (for embedding in a page)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def save_png(fig, path: str | Path, dpi: int = 120) -> Path:
    """Write the figure to ``path`` as PNG (temp file + rename); returns the path."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return Path(path)
