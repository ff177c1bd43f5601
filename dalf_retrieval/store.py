"""The index's SQLite database (written with sqlite-utils, WAL mode).

Tables:
- ``images``: one row per indexed image; ``id`` is the FAISS id. ``words`` holds the
  visual-word histogram, sparse (``SPARSE_MAGIC``, then the uint32 little-endian ids of the
  words that occur and their uint32 counts), or NULL until a vocabulary exists. Format 1
  stored every word's count (dense); such rows still read.
- ``skipped``: files that were not indexed and why (unreadable, duplicate, ...).
- ``index_info``: key/value description of the index (format, vocabulary, encoding, model).
"""

from __future__ import annotations

import os
import sqlite3
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import sqlite_utils

from .errors import RetrievalError

FORMAT_VERSION = 2  # 2: sparse histograms; format 1 indexes read, and are upgraded on the first write
READABLE_FORMATS = (1, 2)
SPARSE_MAGIC = b"\x00SPW"  # as a dense format-1 blob, word 0's count would be 1.5e9: never confused


def connect_read_only(path: Path) -> sqlite3.Connection:
    """A read-only connection to the database at ``path``. On read-only storage SQLite cannot
    create the WAL's shared-memory file (``-shm``) beside it; there the file is opened as
    immutable instead, which is safe because nothing can change it on such a medium."""
    uri = Path(path).absolute().as_uri()
    connection = sqlite3.connect(uri + "?mode=ro", uri=True)
    try:
        connection.execute("select 1 from sqlite_master limit 1")
        return connection
    except sqlite3.OperationalError:
        connection.close()
        if os.access(Path(path).parent, os.W_OK):
            raise
    return sqlite3.connect(uri + "?immutable=1", uri=True)


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class Store:
    """Image metadata and index description."""

    def __init__(self, path: Path, read_only: bool = False) -> None:
        self.path = path
        try:
            if read_only:
                connection = connect_read_only(path)
            else:
                connection = sqlite3.connect(path)
            connection.execute("select 1 from sqlite_master limit 1")
        except sqlite3.Error as err:
            raise RetrievalError(f"{path}: cannot open the index database ({err})") from None
        self.db = sqlite_utils.Database(connection)
        if not read_only:
            self.db.enable_wal()
            self._create_tables()

    def _create_tables(self) -> None:
        if "images" not in self.db.table_names():
            self.db["images"].create(
                {
                    "id": int,
                    "path": str,
                    "root": str,
                    "label": str,
                    "width": int,
                    "height": int,
                    "n_keypoints": int,
                    "sha256": str,
                    "mask_path": str,
                    "indexed_at": str,
                    "words": bytes,
                },
                pk="id",
                not_null={"path", "root", "sha256"},
            )
            self.db["images"].create_index(["root", "path"], unique=True)
            self.db["images"].create_index(["sha256"])
        if "skipped" not in self.db.table_names():
            self.db["skipped"].create({"root": str, "path": str, "reason": str, "at": str}, pk=("root", "path"))
        if "index_info" not in self.db.table_names():
            self.db["index_info"].create({"key": str, "value": str}, pk="key")

    # index description -------------------------------------------------------------
    def info(self) -> dict[str, str]:
        return {row["key"]: row["value"] for row in self.db["index_info"].rows}

    def set_info(self, **values: object) -> None:
        with self.db.conn as conn:
            self._upsert_info(conn, values)

    # images --------------------------------------------------------------------------
    def image(self, root: str, path: str) -> dict | None:
        rows = list(self.db["images"].rows_where("root = ? and path = ?", [root, path], limit=1))
        return rows[0] if rows else None

    def image_with_sha(self, sha256: str) -> dict | None:
        rows = list(self.db["images"].rows_where("sha256 = ?", [sha256], limit=1))
        return rows[0] if rows else None

    def images(self, root: str | None = None) -> list[dict]:
        where, args = ("root = ?", [root]) if root is not None else (None, [])
        return list(self.db["images"].rows_where(where, args, order_by="id"))

    def images_by_id(self, ids: list[int], chunk: int = 500) -> dict[int, dict]:
        """Rows by id, in chunks that stay under SQLite's limit on bound variables."""
        found: dict[int, dict] = {}
        for start in range(0, len(ids), chunk):
            part = ids[start : start + chunk]
            found.update((r["id"], r) for r in self.db["images"].rows_where(f"id in ({','.join('?' * len(part))})", part))
        return found

    # Every change to the images (and the vocabulary they are histogrammed with) commits in
    # one transaction together with a bump of ``generation``, so derived files can tell
    # whether they are current. Plain sqlite3 statements: sqlite-utils commits on its own.
    def add_image(self, row: dict) -> int:
        columns = ", ".join(row)
        with self.db.conn as conn:
            conn.execute("delete from skipped where root = ? and path = ?", [row["root"], row["path"]])
            cursor = conn.execute(f"insert into images ({columns}) values ({', '.join('?' * len(row))})", list(row.values()))
            self._bump(conn)
            return cursor.lastrowid

    def remove_images(self, ids: list[int]) -> None:
        with self.db.conn as conn:
            conn.executemany("delete from images where id = ?", [(i,) for i in ids])
            self._bump(conn)

    def set_words(self, words: dict[int, np.ndarray], **info: object) -> None:
        """Store new histograms and the ``index_info`` entries that go with them, atomically."""
        with self.db.conn as conn:
            conn.executemany("update images set words = ? where id = ?", [(encode_words(c), i) for i, c in words.items()])
            self._upsert_info(conn, info)
            self._bump(conn)

    def generation(self) -> int:
        return int(self.info()["generation"])

    @staticmethod
    def _upsert_info(conn: sqlite3.Connection, info: dict[str, object]) -> None:
        conn.executemany(
            "insert into index_info (key, value) values (?, ?) on conflict(key) do update set value = excluded.value",
            [(k, str(v)) for k, v in info.items()],
        )

    @staticmethod
    def _bump(conn: sqlite3.Connection) -> None:
        conn.execute("update index_info set value = cast(value as integer) + 1 where key = 'generation'")

    def record_skip(self, root: str, path: str, reason: str) -> None:
        with self.db.conn:
            self.db["skipped"].upsert({"root": root, "path": path, "reason": reason, "at": now()}, pk=("root", "path"))

    def skipped(self) -> list[dict]:
        return list(self.db["skipped"].rows)

    def word_matrix(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(ids, counts) of every image with a histogram, ordered by id."""
        rows = self.db.execute("select id, words from images where words is not null order by id").fetchall()
        ids = np.array([r[0] for r in rows], np.int64)
        counts = np.stack([decode_words(r[1], size) for r in rows]) if rows else np.zeros((0, size), np.uint32)
        return ids, counts

    def close(self) -> None:
        self.db.conn.close()


def encode_words(counts: np.ndarray) -> bytes:
    """A histogram as its sparse blob: an image uses a few hundred of thousands of words."""
    words = np.flatnonzero(counts)
    return SPARSE_MAGIC + words.astype("<u4").tobytes() + np.asarray(counts)[words].astype("<u4").tobytes()


def decode_words(blob: bytes, size: int) -> np.ndarray:
    """The dense (size,) uint32 histogram of a sparse or format-1 blob."""
    if not blob.startswith(SPARSE_MAGIC):
        return np.frombuffer(blob, "<u4").astype(np.uint32)
    pairs = np.frombuffer(blob[len(SPARSE_MAGIC):], "<u4").reshape(2, -1)
    counts = np.zeros(size, np.uint32)
    counts[pairs[0]] = pairs[1]
    return counts
