"""Writing a finished figure: PNG rendered in memory, written atomically, figure released."""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gsat.data.kitti import atomic_write_bytes


def save_png(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Render `fig` as PNG into `path` atomically (a reader never sees half a file) and close it; returns the path."""
    if not isinstance(fig.canvas, FigureCanvasAgg):  # a bare Figure() has no drawing canvas yet
        FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    if fig.canvas.manager is not None:  # created through pyplot: drop it from pyplot's registry
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path
