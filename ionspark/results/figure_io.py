"""Writing a finished matplotlib figure: one place for every package's plots."""

from __future__ import annotations

from pathlib import Path


def supported_extensions(fig=None) -> list[str]:
    """The image types matplotlib can write (of ``fig``'s canvas, else the default's)."""
    if fig is not None:
        return sorted(fig.canvas.get_supported_filetypes())
    from matplotlib.backend_bases import FigureCanvasBase

    return sorted(FigureCanvasBase.get_supported_filetypes())


def check_figure_path(path, fig=None) -> Path:
    """``path`` as a Path, or a ValueError naming it if it is a directory or its
    extension is not an image type matplotlib writes. A CLI calls this before
    its long work, so a bad ``--plot`` costs nothing."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not an image file")
    known = supported_extensions(fig)
    ext = path.suffix.lower().lstrip(".")
    if ext not in known:
        what = f"extension '.{ext}'" if ext else "no extension"
        raise ValueError(f"{path} has {what}; give an image file ({', '.join(known)})")
    return path


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Lay out, write and close ``fig``. The file appears under its final name
    only when whole (written beside it, then renamed), so an interrupted run
    never leaves a half image that looks like a result. A path that is a
    directory or has no image extension is a ValueError naming it; a failed
    write is an OSError naming ``path``, never the temporary file."""
    import matplotlib.pyplot as plt

    try:
        path = check_figure_path(path, fig)
    except ValueError:
        plt.close(fig)
        raise
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        fig.tight_layout()
        # the format is given, as the temporary name's suffix would not be read right
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lower().lstrip("."))
        tmp.replace(path)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
