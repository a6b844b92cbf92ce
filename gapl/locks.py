"""Directory locks: one writer per run or artifact directory at a time.

A :class:`DirLock` holds an exclusive ``fcntl.flock`` on ``<directory>/.lock`` for as long as
its context is open. The kernel releases the lock when the holder exits for any reason (even
``kill -9``), so a lock never outlives its process and needs no stale-lock cleanup. The file
keeps a description of the holder (pid, host, start time, command line), which the error of a
second writer quotes.

Example:
    >>> from gapl.locks import DirLock
    >>> with DirLock("runs/gapl_ppo/highway-gapl-s0", what="run directory (out=)"):
    ...     pass  # write checkpoints, logs, summaries
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

from gapl.config import ConfigError

LOCK_NAME = ".lock"


class LockedError(ConfigError):
    """Another live process holds the directory's lock. Recipes print it as ``error: ...`` (exit 2)."""


class DirLock:
    """Exclusive, non-blocking lock on a directory (created if missing).

    Args:
        directory: the directory to lock; ``<directory>/.lock`` is the lock file.
        what: how the error names the directory (e.g. ``"run directory (out=)"``).
        name: the lock file's name in ``directory``; two locks of one directory with different
            names are independent (a cell runner and the run it starts).

    Raises:
        LockedError: on ``__enter__`` when another process holds the lock; the message names the
            directory and the holder (pid, host, start time, command).
    """

    def __init__(self, directory: str | os.PathLike, what: str = "directory", name: str = LOCK_NAME):
        self.directory = Path(directory)
        self.what = what
        self.name = name
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        return self.directory / self.name

    def acquire(self) -> DirLock:
        if self._fd is not None:
            return self
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise LockedError(
                f"{self.what} {self.directory} is in use by another process ({holder}); wait for it to "
                f"finish or stop it, or choose another directory"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # closing the descriptor releases the flock

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "holder unknown"
    return f"pid {info.get('pid')} on {info.get('host')} since {info.get('started')}: {info.get('command')}"
