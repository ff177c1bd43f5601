"""The index directory: the names of its files, what state it is in, and its writer lock.

A directory holds an index when its database is complete (``ready``). While an index is
created, ``index.creating`` exists, so a creation cut short is told from a damaged or
foreign database, which is never deleted or overwritten.
"""

from __future__ import annotations

import errno
import sqlite3
import time
import zipfile
import zlib
from pathlib import Path

from ..errors import DamagedIndexError, IndexLockedError, RetrievalError
from . import guarded_sqlite
from .store import connect_read_only

DB_FILE, FEATURES_DB, LOCK_FILE = "index.sqlite", "features.sqlite", "index.lock"
LOCK_ATTEMPTS, LOCK_RETRY_SECONDS = 5, 0.02  # a writer's tries for the lock before it is refused
CREATING_FILE = "index.creating"  # present from before the database exists until its description is written
# what reading a missing, truncated or damaged file of the index raises: numpy's .npz reader
# raises zipfile's and zlib's own errors (a bad CRC, a cut archive), FAISS a RuntimeError
CANNOT_READ = "cannot be read now"  # an index_state that is not damage: the file may well be sound
UNREADABLE_ERRORS = (OSError, ValueError, KeyError, EOFError, RuntimeError, zipfile.BadZipFile, zlib.error)


def index_state(directory: Path) -> str:
    """What ``directory`` holds: "absent" (no database), "creating" (a creation was cut
    short: the marker written before anything else is still there), "ready" (a completely
    created index), or else why its database is no usable index."""
    if directory.exists() and not directory.is_dir():
        return "not a directory"
    if (directory / CREATING_FILE).exists():
        return "creating"
    path = directory / DB_FILE
    if not path.exists():
        return "absent"
    try:
        connection = connect_read_only(path)
        try:
            ours = connection.execute("select 1 from sqlite_master where type = 'table' and name = 'index_info'").fetchone()
            found = ours and connection.execute("select 1 from index_info where key = 'created_at'").fetchone()
        finally:
            connection.close()
    except sqlite3.Error as err:
        if not guarded_sqlite.is_damage(err):  # full (no room for the shared-memory file), busy, failing
            return f"{DB_FILE} {CANNOT_READ} ({err}; on a full disk SQLite has no room for its shared-memory file)"
        return f"{DB_FILE} is damaged or not an SQLite database ({getattr(err, 'reason', err)})"
    return "ready" if found else f"{DB_FILE} is not a dalf-retrieval index (it describes no index)"


def index_exists(directory: Path) -> bool:
    """Whether ``directory`` holds a completely created index."""
    return index_state(directory) == "ready"


def refuse_unusable(directory: Path, state: str) -> None:
    """Raise for a state that is neither absent, nor cut short, nor ready."""
    if state == "not a directory":
        raise RetrievalError(f"{directory}: not a directory")
    if state.startswith(f"{DB_FILE} {CANNOT_READ}"):
        raise RetrievalError(f"{directory}: {state}; nothing was changed")
    if state not in ("absent", "creating", "ready"):
        raise DamagedIndexError(
            f"{directory}: {state}; it was left untouched: move it away, or use another index directory"
        )


def writer_lock(directory: Path):
    """An exclusive lock on ``index.lock``: one writer per index; the OS frees it when the
    process ends, however it ends. (No locking where fcntl does not exist.)"""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        handle = open(directory / LOCK_FILE, "a")
    except OSError as err:
        reason = "it is read-only" if err.errno in (errno.EROFS, errno.EACCES, errno.EPERM) else err.strerror
        raise RetrievalError(f"{directory}: cannot write to this index: {reason}") from None
    for attempt in range(LOCK_ATTEMPTS):  # a few: ``writer_active`` holds a shared lock for an instant
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return handle
        except OSError:
            if attempt + 1 < LOCK_ATTEMPTS:
                time.sleep(LOCK_RETRY_SECONDS)
    handle.close()
    raise IndexLockedError(f"{directory}: another process is writing to this index; wait for it to finish")


def writer_active(directory: Path) -> bool:
    """Whether a writer holds the index's lock now (this process's own included): a shared
    lock tried and released at once; the lock file is never created here."""
    try:
        import fcntl
    except ImportError:
        return False
    try:
        handle = open(directory / LOCK_FILE, "rb")
    except OSError:
        return False
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
    return False
