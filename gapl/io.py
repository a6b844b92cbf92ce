"""Atomic file writes and provenance: a killed job never leaves a half-written file behind.

Every writer goes to a temporary file in the same directory, flushes and fsyncs it, then
``os.replace``s it onto the target (atomic on POSIX).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files: give the result the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_stale_temps(path: str | os.PathLike, pattern: str | None = None) -> int:
    """Delete the temporary files a killed :func:`atomic_write_bytes` of ``path`` left behind
    (``.<name>.*.tmp`` next to it; with ``pattern``, every ``.<pattern>.*.tmp`` in the directory
    ``path``). Call it only when no other writer of those files runs. Returns how many were removed."""
    path = Path(path)
    directory, name = (path, pattern) if pattern is not None else (path.parent, path.name)
    removed = 0
    for tmp in directory.glob(f".{name}.*.tmp"):
        tmp.unlink(missing_ok=True)
        removed += 1
    return removed


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def atomic_save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine a generated artifact."""
    out = {}
    for name in ("gapl", "torch", "torchrl", "tensordict", "highway-env", "gymnasium", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
