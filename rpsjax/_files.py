"""Writing result files: atomically (a temporary file and a rename) and readable by others.

The bottom layer for every module that writes (the CLI, the studies, the figures). A written
file gets the mode the user's umask gives a new file (``mkstemp``'s private ``0600`` would
survive the rename otherwise). Failures are :class:`OutputError`, one line naming the path.
"""

from __future__ import annotations

import io
import json
import math
import os
import sys
import tempfile


class OutputError(OSError):
    """A result file could not be written (missing folder, no permission, disk full)."""


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; the folder must exist."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise OutputError(f"{path}: cannot write: folder {directory} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".rpsjax-", suffix=".tmp")
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise OutputError(f"{path}: cannot write: {e.strerror}") from None
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_writable(path, folder: bool = False) -> None:
    """An OutputError now, before any work, when ``path`` cannot be written: a file (its folder
    must exist and take a new file) or, with ``folder``, a folder (created when missing).
    ``None`` and ``-`` (standard output) pass."""
    if path in (None, "-"):
        return
    path = os.fspath(path)
    if folder:
        try:
            os.makedirs(path, exist_ok=True)
        except OSError as e:
            raise OutputError(f"{path}: cannot create the folder: {e.strerror}") from None
        directory = path
    else:
        if os.path.isdir(path):
            raise OutputError(f"{path}: is a folder; expected a file name")
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise OutputError(f"{path}: cannot write: folder {directory} does not exist")
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".rpsjax-", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{path}: cannot write{' into the folder' if folder else ''}: {e.strerror}") from None


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def json_text(obj, indent: int = 1) -> str:
    """Standard JSON (NaN and infinities written as null) with a final newline."""
    return json.dumps(_finite(obj), indent=indent, allow_nan=False) + "\n"


def write_text(path, text: str) -> None:
    """Write text to ``path`` atomically; ``None`` or ``-`` is standard output."""
    if path in (None, "-"):
        sys.stdout.write(text)
        return
    write_bytes(path, text.encode())


def save_npz(path, arrays: dict, compressed: bool = True) -> None:
    """``arrays`` (name: array) as ``.npz`` to ``path``, atomically; ``compressed`` False for a
    file rewritten often (a run's checkpoint: compressing its histograms costs more than writing them)."""
    import numpy as np

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    write_bytes(path, buf.getvalue())


def save_figure(fig, path, dpi: int = 110) -> None:
    """Save a matplotlib figure to ``path`` (format from its extension) atomically and close it.

    PNG metadata carries no software version or date, so the same figure gives the same bytes.
    """
    import matplotlib.pyplot as plt

    ext = os.path.splitext(os.fspath(path))[1].lstrip(".") or "png"
    buf = io.BytesIO()
    metadata = {"Software": None} if ext == "png" else None
    fig.savefig(buf, format=ext, dpi=dpi, metadata=metadata)
    plt.close(fig)
    write_bytes(path, buf.getvalue())
