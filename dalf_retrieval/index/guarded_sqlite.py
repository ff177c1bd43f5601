"""SQLite connections whose damage errors say which file is damaged.

SQLite finds a damaged page only when a statement reads it, which may be long after the
database opened ("database disk image is malformed"), anywhere in the engine. Connections
made here turn those errors, wherever they surface, into ``DamagedDatabaseError``: one line
naming the database file, reported by the command line as a refusal and by the service as
503. It is still an ``sqlite3.DatabaseError``, so code that handles SQLite's errors sees it.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from ..errors import DamagedIndexError

DAMAGE_CODES = ("SQLITE_CORRUPT", "SQLITE_NOTADB")  # and their extended codes (SQLITE_CORRUPT_VTAB, ...)


class DamagedDatabaseError(DamagedIndexError, sqlite3.DatabaseError):
    """A database file of the index is damaged; nothing was written to it. ``reason``:
    SQLite's own words."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path} is damaged ({reason}); it was left untouched: restore it from a backup,"
                         " or build the index anew in another directory")
        self.reason = reason


def is_damage(err: BaseException) -> bool:
    """Whether SQLite's error says the file's contents are damaged (not busy, full or locked)."""
    name = getattr(err, "sqlite_errorname", "") or ""
    if name:
        return name.startswith(DAMAGE_CODES)
    return isinstance(err, sqlite3.DatabaseError) and ("malformed" in str(err) or "not a database" in str(err))


def is_full(err: BaseException) -> bool:
    """Whether SQLite's error says the disk has no room: for the database ("database or disk
    is full"), or for the shared-memory file of its write-ahead log ("disk I/O error")."""
    name = getattr(err, "sqlite_errorname", "") or ""
    return name in ("SQLITE_FULL", "SQLITE_IOERR_SHMSIZE") or (isinstance(err, sqlite3.OperationalError) and "disk is full" in str(err))


def _guarded(path: Path, call, *args):
    """``call(*args)``, with damage that SQLite reports raised as ``DamagedDatabaseError`` for ``path``."""
    try:
        return call(*args)
    except sqlite3.Error as err:
        if isinstance(err, DamagedDatabaseError) or not is_damage(err):
            raise
        raise DamagedDatabaseError(path, str(err)) from None


class _Cursor(sqlite3.Cursor):
    def _guard(self, call, *args):
        return _guarded(self.connection.path, call, *args)

    def execute(self, *args):
        return self._guard(super().execute, *args)

    def executemany(self, *args):
        return self._guard(super().executemany, *args)

    def fetchone(self):
        return self._guard(super().fetchone)

    def fetchmany(self, *args):
        return self._guard(super().fetchmany, *args)

    def fetchall(self):
        return self._guard(super().fetchall)

    def __next__(self):
        return self._guard(super().__next__)


class GuardedConnection(sqlite3.Connection):
    """``sqlite3.Connection`` whose statements report damage as ``DamagedDatabaseError``."""

    path: Path

    def cursor(self, factory=_Cursor):
        return super().cursor(factory)

    def _guard(self, call, *args):
        return _guarded(self.path, call, *args)

    def execute(self, *args):
        return self._guard(self.cursor().execute, *args)

    def executemany(self, *args):
        return self._guard(self.cursor().executemany, *args)

    def executescript(self, *args):
        return self._guard(super().executescript, *args)

    def commit(self):
        return self._guard(super().commit)


def connect(path: Path | str, uri: bool = False, name: Path | None = None) -> GuardedConnection:
    """``sqlite3.connect`` with damage reported for ``name`` (default: ``path``)."""
    connection = sqlite3.connect(path, uri=uri, factory=GuardedConnection)
    connection.path = Path(name if name is not None else path)
    return connection
