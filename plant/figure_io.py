"""Writing a finished matplotlib figure: one place for every package's plots."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Lay out, write and close ``fig``. The file appears under its final name
    only when whole (written beside it, then renamed), so an interrupted run
    never leaves a half image that looks like a result."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi)
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
