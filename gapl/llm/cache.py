"""Persistent LLM response cache: sqlite in WAL mode, safe for concurrent processes.

litellm 1.111 removed its disk cache and its in-memory cache imports fastapi on a hit, so gapl
keeps its own. The key is a SHA-256 of the model string, the messages and the sampling
parameters (temperature, max tokens, number of choices, response format, api_base): never of an
API key, which is not stored anywhere.

Faults:

* a missing cache is created race-free: the database is built under a temporary name and
  hard-linked into place, so a process that opens it at the same moment sees either no file or
  a complete database, never a half-made one;
* a regular file that sqlite reports as damaged (``SQLITE_CORRUPT``, ``SQLITE_NOTADB``, or a
  failing ``PRAGMA quick_check``: truncated, zeroed pages, overwritten with other bytes) is moved
  aside to ``<path>.corrupt-<time>-<pid>`` (with its ``-wal`` / ``-shm``; never deleted) and a
  fresh cache is built, under an exclusive lock on ``<path>.lock`` so that two processes never
  both rebuild (the second finds the fresh one);
* anything else (a directory, a path that cannot be opened or written, a read-only file, a
  database locked for longer than :data:`BUSY_TIMEOUT_S`, a sqlite database of another
  program) raises :class:`gapl.config.ConfigError` naming ``llm.cache_path`` and the path, and
  touches nothing;
* a row that cannot be read (damaged bytes inside one row, which ``quick_check`` does not see:
  invalid UTF-8, or JSON that does not decode) is a cache miss, counted in :attr:`stats`
  (``unreadable``); the row is deleted, and the fresh answer replaces it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import secrets
import sqlite3
import stat
import threading
import time
from pathlib import Path
from typing import Any

from gapl.config import ConfigError

log = logging.getLogger("gapl.llm")

_SCHEMA = "CREATE TABLE IF NOT EXISTS responses (key TEXT PRIMARY KEY, model TEXT, value TEXT, created REAL)"
_COLUMNS = ["key", "model", "value", "created"]
BUSY_TIMEOUT_S = 30.0
"""How long a connection waits for another process's lock before giving up."""
_DAMAGED = {"SQLITE_CORRUPT", "SQLITE_NOTADB"}


def cache_key(model: str, messages: list[dict[str, Any]], params: dict[str, Any]) -> str:
    blob = json.dumps({"model": model, "messages": messages, "params": params}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


class _Damaged(Exception):
    """The file at the path is a damaged sqlite database (internal: triggers the rebuild)."""


class _QuickCheckFailed(sqlite3.DatabaseError):
    """``PRAGMA quick_check`` did not answer ``ok``."""


class _Busy(Exception):
    """sqlite reported a lock conflict without waiting (internal: the open is retried)."""


def _primary(err: sqlite3.Error) -> str:
    """The primary sqlite result code name of ``err`` (``SQLITE_IOERR_READ`` -> ``SQLITE_IOERR``)."""
    name = getattr(err, "sqlite_errorname", None) or ""
    return "_".join(name.split("_")[:2])


def _is_damaged(err: sqlite3.Error) -> bool:
    """True for sqlite's "this file is damaged" errors (primary codes CORRUPT and NOTADB), not for
    "cannot open", "read-only", "locked", "disk full" or I/O errors."""
    return isinstance(err, _QuickCheckFailed) or _primary(err) in _DAMAGED


class ResponseCache:
    """``get(key) -> dict | None`` and ``put(key, model, value)``; one connection per thread.

    Raises:
        ConfigError: ``path`` is not usable as a cache (see the module docstring); nothing at the
            path is moved or changed then.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._local = threading.local()
        self._stats_lock = threading.Lock()
        self.rebuilt = False
        self.moved_to: Path | None = None  # where a damaged database was moved
        self.stats = {"hits": 0, "misses": 0, "unreadable": 0}
        self._pending: dict[str, tuple[str, str, str, float]] | None = None  # rows queued by batched()
        self._pending_lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise self._error(f"cannot create its folder {str(self.path.parent)!r} ({err.strerror or err})") from None
        busy = 0
        for _ in range(8):  # another process may rebuild the file between our check and our lock
            try:
                self._open_checked(last_try=busy >= 2)
                return
            except _Damaged as damage:
                if self._rebuild(damage.args[0], str(damage.args[1])):
                    return
            except _Busy:  # a lock conflict sqlite reports at once (no wait): try again shortly
                busy += 1
                time.sleep(0.2 * busy)
        raise self._error("its database keeps changing while it is opened; is another program rewriting it?")

    # ----------------------------------------------------------------- opening
    def _error(self, why: str) -> ConfigError:
        return ConfigError(f"llm.cache_path={str(self.path)!r}: {why}. Set llm.cache_path to a file path in a "
                           "writable folder (it is created if missing), or to null for no cache")

    def _connect(self, path: Path | None = None) -> sqlite3.Connection:
        conn = sqlite3.connect(path or self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute(_SCHEMA)
        return conn

    def _stat(self) -> os.stat_result | None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return None
        except OSError as err:
            raise self._error(f"cannot be read ({err.strerror or err})") from None
        if stat.S_ISDIR(st.st_mode):
            raise self._error("is a directory, not a cache file")
        if not stat.S_ISREG(st.st_mode):
            raise self._error("is not a regular file")
        return st

    def _create(self) -> None:
        """Build a fresh database under a temporary name, then hard-link it into place (atomic:
        it fails if a file appeared there meanwhile, and that file is then used)."""
        tmp = self.path.with_name(f".{self.path.name}.new-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            conn = self._connect(tmp)
            conn.close()
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                pass  # another process created it first: use theirs
            except OSError:  # a filesystem without hard links: create it under the lock instead
                with self._lock():
                    if not self.path.exists():
                        os.rename(tmp, self.path)
        except sqlite3.Error as err:
            raise self._error(f"cannot create the database ({err})") from None
        except OSError as err:
            raise self._error(f"cannot create the database ({err.strerror or err})") from None
        finally:
            for suffix in ("", "-wal", "-shm", "-journal"):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(f"{tmp}{suffix}")

    def _open_checked(self, last_try: bool = True) -> None:
        st = self._stat()
        if st is None:
            self._create()
            st = self._stat()
            if st is None:
                raise self._error("no database is there right after creating one (a dangling symbolic link?)")
        try:
            conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.Error as err:
            raise self._error(f"sqlite cannot open it ({err})") from None
        try:
            self._check(conn)
        except sqlite3.Error as err:
            if _is_damaged(err):
                raise _Damaged(st.st_ino, err) from None
            if _primary(err) in ("SQLITE_BUSY", "SQLITE_LOCKED"):
                if not last_try:
                    raise _Busy() from None
                raise self._error(f"another process holds a lock on it for over {BUSY_TIMEOUT_S:g} s ({err})") from None
            raise self._error(f"sqlite cannot use it ({err})") from None
        finally:
            conn.close()

    def _check(self, conn: sqlite3.Connection) -> None:
        tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        if tables:
            cols = [r[1] for r in conn.execute("PRAGMA table_info(responses)")] if "responses" in tables else []
            if set(tables) != {"responses"} or cols != _COLUMNS:
                raise ConfigError(f"llm.cache_path={str(self.path)!r}: is a sqlite database but not a gapl LLM "
                                  f"cache (tables {sorted(tables)}); it is left as it is. Point llm.cache_path at "
                                  "another file, or to null for no cache")
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute(_SCHEMA)
        row = conn.execute("PRAGMA quick_check").fetchone()
        if row is None or row[0] != "ok":
            raise _QuickCheckFailed(f"quick_check: {row[0] if row else None}")

    @contextlib.contextmanager
    def _lock(self):
        try:
            fd = os.open(f"{self.path}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise self._error(f"cannot create its lock file {str(self.path)!r}.lock ({err.strerror or err})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _rebuild(self, damaged_ino: int, why: str) -> bool:
        """Move the damaged database aside and build a fresh one; False if another process has
        replaced it meanwhile (the caller then opens what is there now)."""
        with self._lock():
            st = self._stat()
            if st is None or st.st_ino != damaged_ino:
                return False
            try:
                conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
                try:
                    self._check(conn)
                    return False  # healthy now (e.g. a hot journal was rolled back)
                finally:
                    conn.close()
            except sqlite3.Error as err:
                if not _is_damaged(err):
                    raise self._error(f"sqlite cannot use it ({err})") from None
            stamp = time.strftime("%Y%m%d-%H%M%S")
            moved = Path(f"{self.path}.corrupt-{stamp}-{os.getpid()}")
            for suffix in ("", "-wal", "-shm"):
                p = Path(f"{self.path}{suffix}")
                if p.exists():
                    os.replace(p, Path(f"{moved}{suffix}"))
            self.rebuilt, self.moved_to = True, moved
            log.warning("llm.cache_path=%r was a damaged sqlite database (%s); moved it to %r and started a "
                        "fresh cache", str(self.path), why, str(moved))
            self._create()
            return True

    # ----------------------------------------------------------------- use
    @property
    def conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._local.conn = self._connect()
        return conn

    def _count(self, key: str) -> None:
        with self._stats_lock:
            self.stats[key] += 1

    def get(self, key: str) -> dict[str, Any] | None:
        """The stored value, or None: never stored, or stored but unreadable (see :meth:`lookup`)."""
        return self.lookup(key)[0]

    def lookup(self, key: str) -> tuple[dict[str, Any] | None, bool]:
        """``(value, unreadable)``: the stored value, or ``(None, False)`` when nothing is stored, or
        ``(None, True)`` when the row cannot be read (damaged bytes, not JSON, not an object): it is
        counted in ``stats["unreadable"]`` and deleted, so that the next answer replaces it. A row
        queued by :meth:`batched` and not yet written is found too."""
        with self._pending_lock:
            queued = self._pending.get(key) if self._pending is not None else None
        if queued is not None:
            self._count("hits")
            return json.loads(queued[2]), False
        try:
            row = self.conn.execute("SELECT CAST(value AS BLOB) FROM responses WHERE key = ?", (key,)).fetchone()
        except sqlite3.DatabaseError as err:
            self.discard(key, f"sqlite cannot read it: {err}")
            return None, True
        if row is None:
            self._count("misses")
            return None, False
        try:
            value = json.loads(bytes(row[0]).decode("utf-8")) if row[0] is not None else None
        except (UnicodeDecodeError, ValueError, RecursionError) as err:
            self.discard(key, f"{type(err).__name__}: {str(err)[:120]}")
            return None, True
        if not isinstance(value, dict):
            self.discard(key, f"a {type(value).__name__}, not an object")
            return None, True
        self._count("hits")
        return value, False

    def discard(self, key: str, why: str) -> None:
        """Count the row of ``key`` as unreadable (and as a miss) and delete it (best effort)."""
        with self._stats_lock:
            self.stats["unreadable"] += 1
            self.stats["misses"] += 1
        log.warning("LLM cache %r: the row of key %s… is unreadable (%s); treated as a miss and replaced by the next "
                    "answer", str(self.path), key[:12], why)
        with contextlib.suppress(sqlite3.Error):
            self.conn.execute("DELETE FROM responses WHERE key = ?", (key,))

    _INSERT = "INSERT OR REPLACE INTO responses (key, model, value, created) VALUES (?, ?, ?, ?)"

    def put(self, key: str, model: str, value: dict[str, Any]) -> None:
        """Store ``value`` under ``key`` (inside :meth:`batched`: queue it; any thread)."""
        row = (key, model, json.dumps(value), time.time())
        with self._pending_lock:
            if self._pending is not None:
                self._pending[key] = row
                return
        self.conn.execute(self._INSERT, row)

    @contextlib.contextmanager
    def batched(self):
        """Within this block :meth:`put` queues its rows (from any thread) and :meth:`lookup` finds them;
        at its end they are written in one transaction (one sqlite commit instead of one per row),
        also when the block raises. Nested blocks write at the end of the outermost."""
        with self._pending_lock:
            outer = self._pending is None
            if outer:
                self._pending = {}
        try:
            yield self
        finally:
            if outer:
                with self._pending_lock:
                    rows, self._pending = list(self._pending.values()), None
                if rows:
                    conn = self.conn
                    conn.execute("BEGIN IMMEDIATE")
                    try:
                        conn.executemany(self._INSERT, rows)
                    except BaseException:
                        conn.execute("ROLLBACK")
                        raise
                    conn.execute("COMMIT")

    def __len__(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM responses").fetchone()[0])

    def close(self) -> None:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None
