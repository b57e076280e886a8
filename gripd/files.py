"""Files that appear whole or not at all: the one way gripd writes a file a reader may
open at any moment (a cycle's summary and plot, a black-box episode, the calibration)."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

from gripd.errors import OutputError


def write_whole(path: Path, data: bytes, *, sync: bool = False) -> None:
    """``data`` into ``path`` through a temporary file beside it (``.NAME.part``) and a
    rename: a reader sees the old file or the new one, never a part, and a failed write
    leaves no temporary behind (the OSError is raised).  ``sync``: the data and the
    rename are on disk when it returns (a power cut keeps one of the two files)."""
    tmp = path.with_name(f".{path.name}.part")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            if sync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    if sync:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def save_figure(fig: Any, path: Path, dpi: int) -> None:
    """A matplotlib figure into ``path`` (its format from the suffix, png without one),
    whole or not at all; the figure is closed either way.  Raises OutputError."""
    import matplotlib.pyplot as plt

    try:
        buf = io.BytesIO()
        fig.savefig(buf, dpi=dpi, format=path.suffix.lstrip(".").lower() or "png")
        write_whole(path, buf.getvalue())
    except OSError as exc:
        raise OutputError(f"cannot write plot {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
