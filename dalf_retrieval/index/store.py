"""The index's SQLite database (written with sqlite-utils, WAL mode).

Tables:
- ``images``: one row per indexed image; ``id`` is the FAISS id. ``words`` holds the
  visual-word histogram, sparse (``SPARSE_MAGIC``, then the uint32 little-endian ids of the
  words that occur and their uint32 counts), or NULL until a vocabulary exists.
- ``skipped``: files that were not indexed and why (unreadable, duplicate, ...).
- ``index_info``: key/value description of the index (configuration, vocabulary, model).
- ``migrations``: the schema's migrations applied, in order (``migrations``: its version).
- ``vector_changes``: the images added, removed or re-histogrammed, in order, since the
  vector checkpoint last written (``vectors.py`` replays them: O(changes), not O(images)).
- ``excluded``: files removed on purpose (root, key, when), which indexing their folder
  leaves out until they are added again by name.
- ``links``: verified links between indexed images (``rerank.links``), one row each way
  (image, other, verified matches); ``images.linked`` is set once an image's links are made.

Image ids are never reused (``last_image_id``), so a change log entry names one image.
Commits use ``synchronous=NORMAL``: in WAL mode a process crash or kill loses nothing that
was committed; a power cut may undo the last commits but never corrupts the database.
"""

from __future__ import annotations

import os
import sqlite3
from datetime import datetime, timezone
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import sqlite_utils

from ..errors import IncompatibleIndexError, RetrievalError
from . import guarded_sqlite
from .migrations import applied, migrate, schema_problem
from .filters import ImageFilter, key_range
from .rows import ImageRow, RemovalRow, SkipRow

ADDED, REMOVED, CHANGED = 1, 0, 2  # vector_changes.change
SPARSE_MAGIC = b"\x00SPW"  # the header of a histogram's blob


def connect_read_only(path: Path) -> sqlite3.Connection:
    """A read-only connection to the database at ``path``. On read-only storage SQLite cannot
    create the WAL's shared-memory file (``-shm``) beside it; there the file is opened as
    immutable instead, which is safe because nothing can change it on such a medium."""
    uri = Path(path).absolute().as_uri()
    connection = guarded_sqlite.connect(uri + "?mode=ro", uri=True, name=path)
    try:
        connection.execute("select 1 from sqlite_master limit 1")
        return connection
    except sqlite3.OperationalError:
        connection.close()
        if os.access(Path(path).parent, os.W_OK):
            raise
    return guarded_sqlite.connect(uri + "?immutable=1", uri=True, name=path)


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
                connection = guarded_sqlite.connect(path)
            connection.execute("select 1 from sqlite_master limit 1")
        except sqlite3.Error as err:
            raise RetrievalError(f"{path}: cannot open the index database ({err})") from None
        self._db = sqlite_utils.Database(connection)
        try:
            if not read_only:
                self._db.enable_wal()
                self._db.execute("pragma synchronous = normal")
                migrate(self._db)  # a writer brings the schema up to date (``migrations``)
            problem = schema_problem(self._db)
        except ValueError as err:
            problem = str(err)
        if problem is not None:
            connection.close()
            raise IncompatibleIndexError(f"{path}: {problem}")

    def integrity(self) -> list[str]:
        """SQLite's integrity check of the database: ["ok"] when sound, else what is damaged
        (a page too damaged for the check to go on: SQLite's error)."""
        try:
            return [line for (line,) in self._db.execute("pragma integrity_check").fetchall()]
        except guarded_sqlite.DamagedDatabaseError as err:
            return [err.reason]

    def schema(self) -> str:
        """The schema's version: the last migration applied (``migrations``)."""
        return (applied(self._db) or ["none"])[-1]

    # index description -------------------------------------------------------------
    def info(self) -> dict[str, str]:
        return {row["key"]: row["value"] for row in self._db["index_info"].rows}

    def set_info(self, **values: object) -> None:
        with self._db.conn as conn:
            self._upsert_info(conn, values)

    # images --------------------------------------------------------------------------
    def image(self, root: str, path: str) -> ImageRow | None:
        rows = list(self._db["images"].rows_where("root = ? and path = ?", [root, path], limit=1))
        return rows[0] if rows else None

    def image_with_sha(self, sha256: str) -> ImageRow | None:
        rows = list(self._db["images"].rows_where("sha256 = ?", [sha256], limit=1))
        return rows[0] if rows else None

    def images(self, root: str | None = None) -> list[ImageRow]:
        """Rows without their histograms (a collection's histograms may not fit in memory)."""
        where, args = ("root = ?", [root]) if root is not None else (None, [])
        columns = [c for c in self._db["images"].columns_dict if c != "words"]
        return list(self._db["images"].rows_where(where, args, order_by="id", select=", ".join(columns)))

    def iter_images(self, chunk: int = 1000) -> Iterator[ImageRow]:
        """Every row without its histogram, by id, read ``chunk`` rows at a time: listing a
        collection of millions holds one page in memory, never the whole table."""
        columns = ", ".join(c for c in self._db["images"].columns_dict if c != "words")
        last = 0
        while True:
            rows = list(self._db["images"].rows_where("id > ?", [last], order_by="id", select=columns, limit=chunk))
            yield from rows
            if len(rows) < chunk:
                return
            last = rows[-1]["id"]

    def page_images(self, after: int, limit: int, label: str | None = None, containing: str | None = None) -> tuple[list[ImageRow], int]:
        """Up to ``limit`` rows (without histograms) by id after ``after``, of one ``label``
        and/or with ``containing`` in their key, and how many rows match in all. Keyset
        pagination: a page deep into millions costs what the first does."""
        where, args = [], []
        if label is not None:
            where.append("label = ?")
            args.append(label)
        if containing:
            where.append("path like ? escape '\\'")
            args.append("%" + containing.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%")
        columns = ", ".join(c for c in self._db["images"].columns_dict if c != "words")
        matching = " and ".join(where) or "1"
        rows = self._db.execute(
            f"select {columns} from images where id > ? and {matching} order by id limit ?", [after, *args, limit]
        ).fetchall()
        names = [c for c in self._db["images"].columns_dict if c != "words"]
        (total,) = self._db.execute(f"select count(*) from images where {matching}", args).fetchone()
        return [dict(zip(names, r)) for r in rows], int(total)

    def ids_matching(self, kept: ImageFilter) -> np.ndarray:
        """The sorted ids of the images ``kept`` keeps, found through the indexes on label, key
        and time (``migrations``): a filter keeping 1% of 10^6 images reads 1% of the rows."""
        where, args = [], []
        if kept.labels:
            where.append(f"label in ({','.join('?' * len(kept.labels))})")
            args += list(kept.labels)
        if kept.under:
            where.append("path >= ? and path < ?")
            args += list(key_range(kept.under))
        if kept.since:
            where.append("indexed_at >= ?")
            args.append(kept.since)
        found = self._db.execute(f"select id from images where {' and '.join(where) or '1'} order by id", args).fetchall()
        return np.array([i for (i,) in found], np.int64)

    def roots(self, most: int) -> list[str]:
        """Up to ``most`` of the collection folders images are indexed under."""
        return [root for (root,) in self._db.execute("select distinct root from images limit ?", [most])]

    def images_with_key(self, path: str) -> list[ImageRow]:
        """Rows whose key (path relative to their root) is ``path``, under any root."""
        return list(self._db["images"].rows_where("path = ?", [path]))

    def encoded_words(self) -> dict[int, bytes | None]:
        """Every image's stored histogram as written (``encode_words``; None: none yet)."""
        return dict(self._db.execute("select id, words from images").fetchall())

    def update_file_stat(self, image_id: int, stat: os.stat_result) -> None:
        """Record the size and modification time of an indexed file whose content is unchanged."""
        self._db["images"].update(image_id, {"file_size": stat.st_size, "file_mtime_ns": stat.st_mtime_ns})

    def move_image(self, image_id: int, root: str, path: str, label: str, mask_path: str | None, stat: os.stat_result) -> None:
        """Re-key an indexed image whose file moved with its content unchanged: its id,
        features, words and links stay; only where it is (and its label) changes."""
        self._db["images"].update(image_id, {"root": root, "path": path, "label": label, "mask_path": mask_path,
                                             "file_size": stat.st_size, "file_mtime_ns": stat.st_mtime_ns})

    def histogrammed(self) -> int:
        """Images that have a histogram (all of them once a vocabulary exists)."""
        return int(self._db.execute("select count(*) from images where words is not null").fetchone()[0])

    def histogrammed_ids(self) -> np.ndarray:
        """The ids of the images that have a histogram, ascending."""
        rows = self._db.execute("select id from images where words is not null order by id").fetchall()
        return np.array([i for (i,) in rows], np.int64)

    def totals(self) -> tuple[int, int]:
        """(images, keypoints) in the index."""
        count, keypoints = self._db.execute("select count(*), coalesce(sum(n_keypoints), 0) from images").fetchone()
        return int(count), int(keypoints)

    def counts(self) -> dict[str, int]:
        """images, labels, keypoints and images_without_keypoints, in one pass over the rows."""
        images, labels, keypoints, empty = self._db.execute(
            "select count(*), count(distinct label),"
            " coalesce(sum(n_keypoints), 0), coalesce(sum(n_keypoints = 0), 0) from images"
        ).fetchone()
        return {"images": images, "labels": labels, "keypoints": keypoints, "images_without_keypoints": empty}

    def images_by_id(self, ids: list[int], chunk: int = 500) -> dict[int, ImageRow]:
        """Rows by id, in chunks that stay under SQLite's limit on bound variables."""
        found: dict[int, ImageRow] = {}
        for start in range(0, len(ids), chunk):
            part = ids[start : start + chunk]
            found.update((r["id"], r) for r in self._db["images"].rows_where(f"id in ({','.join('?' * len(part))})", part))
        return found

    # Every change to the images (and the vocabulary they are histogrammed with) commits in
    # one transaction together with a bump of ``generation``, so derived files can tell
    # whether they are current. Plain sqlite3 statements: sqlite-utils commits on its own.
    def add_image(self, row: dict) -> int:
        return self.add_images([row])[0]

    def add_images(self, rows: list[dict]) -> list[int]:
        """Insert rows (all with the same columns) in one transaction; returns their ids."""
        if not rows:
            return []
        with self._db.conn as conn:
            keys = [(r["root"], r["path"]) for r in rows]
            conn.executemany("delete from skipped where root = ? and path = ?", keys)
            conn.executemany("delete from excluded where root = ? and path = ?", keys)  # added by name: welcome again
            (last,) = conn.execute(
                "select max(coalesce((select cast(value as integer) from index_info where key = 'last_image_id'), 0),"
                " coalesce((select max(id) from images), 0))"
            ).fetchone()
            ids = list(range(last + 1, last + 1 + len(rows)))
            columns = ["id", *rows[0]]
            conn.executemany(
                f"insert into images ({', '.join(columns)}) values ({', '.join('?' * len(columns))})",
                [(i, *r.values()) for i, r in zip(ids, rows)],
            )
            self._upsert_info(conn, {"last_image_id": ids[-1]})
            conn.executemany("insert into vector_changes (image_id, change) values (?, ?)", [(i, ADDED) for i in ids])
            self._bump(conn)
            return ids

    def remove_images(self, ids: list[int], exclude: Iterable[tuple[str, str]] = ()) -> None:
        """Delete rows; the (root, key) pairs of ``exclude`` are recorded in ``excluded`` in
        the same transaction, so a removal that sticks is never half done."""
        at = now()
        with self._db.conn as conn:
            conn.executemany("delete from images where id = ?", [(i,) for i in ids])
            for i in ids:  # links both ways: its own rows, then its neighbours' rows to it
                others = [row[0] for row in conn.execute("select other_id from links where image_id = ?", [i])]
                conn.executemany("delete from links where image_id = ? and other_id = ?", [(o, i) for o in others])
            conn.executemany("delete from links where image_id = ?", [(i,) for i in ids])
            conn.executemany(
                "insert into excluded (root, path, at) values (?, ?, ?) on conflict(root, path) do update set at = excluded.at",
                [(root, path, at) for root, path in exclude],
            )
            conn.executemany("insert into vector_changes (image_id, change) values (?, ?)", [(i, REMOVED) for i in ids])
            self._bump(conn)

    def unlinked_ids(self) -> list[int]:
        """The images whose links are not made yet, oldest first."""
        return [row[0] for row in self._db.execute("select id from images where linked is null order by id")]

    def add_links(self, found: dict[int, list[tuple[int, int]]]) -> None:
        """Store each image's (other id, verified) links both ways and mark the images
        linked, in one transaction; links to images removed meanwhile are dropped."""
        others = sorted({other for links in found.values() for other, _ in links})
        with self._db.conn as conn:
            present = {row[0] for row in conn.execute(f"select id from images where id in ({', '.join('?' * len(others))})", others)}
            rows = [(i, other, verified) for i, links in found.items() for other, verified in links if other in present]
            conn.executemany("insert or replace into links (image_id, other_id, verified) values (?, ?, ?)", rows)
            conn.executemany("insert or replace into links (image_id, other_id, verified) values (?, ?, ?)", [(o, i, v) for i, o, v in rows])
            conn.executemany("update images set linked = 1 where id = ?", [(i,) for i in found])

    def links_of(self, ids: Iterable[int]) -> dict[int, list[tuple[int, int]]]:
        """Image id -> its (other id, verified) links, for the given ids."""
        wanted = list(ids)
        if not wanted:
            return {}
        links: dict[int, list[tuple[int, int]]] = {}
        rows = self._db.execute(
            f"select image_id, other_id, verified from links where image_id in ({', '.join('?' * len(wanted))})", wanted,
        )
        for image_id, other, verified in rows:
            links.setdefault(image_id, []).append((other, verified))
        return links

    def all_links(self, chunk: int = 100_000) -> Iterator[tuple[int, int, int]]:
        """Each link once (image id < other id) with its verified matches, read in chunks."""
        last = (-1, -1)
        while True:
            rows = self._db.execute(
                "select image_id, other_id, verified from links where image_id < other_id and (image_id, other_id) > (?, ?)"
                " order by image_id, other_id limit ?", [*last, chunk]).fetchall()
            yield from rows
            if len(rows) < chunk:
                return
            last = rows[-1][:2]

    def link_count(self) -> int:
        """Links stored, each counted once."""
        return self._db.execute("select count(*) from links").fetchone()[0] // 2

    def set_words(self, words: dict[int, np.ndarray], **info: object) -> None:
        """Store new histograms and the ``index_info`` entries that go with them, atomically."""
        with self._db.conn as conn:
            conn.executemany("update images set words = ? where id = ?", [(encode_words(c), i) for i, c in words.items()])
            conn.executemany("insert into vector_changes (image_id, change) values (?, ?)", [(i, CHANGED) for i in words])
            self._upsert_info(conn, info)
            self._bump(conn)

    # the change log ----------------------------------------------------------------------
    def last_change(self) -> int:
        """The newest change's sequence number (0: none)."""
        return int(self._db.execute("select coalesce(max(seq), 0) from vector_changes").fetchone()[0])

    def changes(self, after: int, upto: int) -> list[tuple[int, int]]:
        """(image id, change) of the changes after sequence number ``after`` up to ``upto``, in order."""
        return self._db.execute(
            "select image_id, change from vector_changes where seq > ? and seq <= ? order by seq", [after, upto]
        ).fetchall()

    def forget_changes(self, upto: int) -> None:
        """Drop the log up to ``upto``: a checkpoint holds those changes now."""
        with self._db.conn as conn:
            conn.execute("delete from vector_changes where seq <= ?", [upto])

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
        with self._db.conn:
            self._db["skipped"].upsert({"root": root, "path": path, "reason": reason, "at": now()}, pk=("root", "path"))

    def skipped(self) -> list[SkipRow]:
        return list(self._db["skipped"].rows)

    # files removed on purpose ------------------------------------------------------------
    def exclusions(self, root: str | None = None, path: str | None = None) -> list[RemovalRow]:
        """The recorded exclusions (root, path, at), by root and key: all, or those under
        ``root``, or keyed ``path``."""
        given = {name: value for name, value in (("root", root), ("path", path)) if value is not None}
        where = " and ".join(f"{name} = ?" for name in given) or None
        return list(self._db["excluded"].rows_where(where, list(given.values()), order_by="root, path"))

    def forget_exclusions(self, keys: Iterable[tuple[str, str]]) -> None:
        """Drop the exclusions of these (root, key) pairs: indexing may add them again."""
        with self._db.conn as conn:
            conn.executemany("delete from excluded where root = ? and path = ?", list(keys))

    def histograms(self, size: int, chunk: int = 10_000) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(ids, counts) of every image with a histogram, by id, ``chunk`` images at a time."""
        last = -1
        while True:
            rows = self._db.execute(
                "select id, words from images where words is not null and id > ? order by id limit ?", [last, chunk]
            ).fetchall()
            if not rows:
                return
            last = rows[-1][0]
            yield _matrix(rows, size)

    def histograms_of(self, ids: Iterable[int], size: int, chunk: int = 500) -> tuple[np.ndarray, np.ndarray]:
        """(ids, counts) of those of ``ids`` that are indexed with a histogram, by id."""
        ids = list(ids)
        rows = []
        for start in range(0, len(ids), chunk):
            part = ids[start : start + chunk]
            rows += self._db.execute(
                f"select id, words from images where words is not null and id in ({','.join('?' * len(part))})", part
            ).fetchall()
        return _matrix(sorted(rows), size)

    def snapshot(self) -> sqlite3.Connection:
        """A context that reads one consistent state of the database (a read transaction)."""
        return _Snapshot(self._db.conn)

    def close(self) -> None:
        self._db.conn.close()


class _Snapshot:
    def __init__(self, connection: sqlite3.Connection) -> None:
        self.connection = connection

    def __enter__(self) -> sqlite3.Connection:
        self.connection.execute("begin")
        return self.connection

    def __exit__(self, *exc: object) -> None:
        self.connection.execute("rollback")


def _matrix(rows: list[tuple[int, bytes]], size: int) -> tuple[np.ndarray, np.ndarray]:
    ids = np.array([r[0] for r in rows], np.int64)
    counts = np.stack([decode_words(r[1], size) for r in rows]) if rows else np.zeros((0, size), np.uint32)
    return ids, counts


def encode_words(counts: np.ndarray) -> bytes:
    """A histogram as its sparse blob: an image uses a few hundred of thousands of words."""
    words = np.flatnonzero(counts)
    return SPARSE_MAGIC + words.astype("<u4").tobytes() + np.asarray(counts)[words].astype("<u4").tobytes()


def decode_words(blob: bytes, size: int) -> np.ndarray:
    """The dense (size,) uint32 histogram of a blob (ValueError: not one)."""
    if not blob.startswith(SPARSE_MAGIC):
        raise ValueError(f"not a histogram blob (header {blob[:4].hex()})")
    pairs = np.frombuffer(blob[len(SPARSE_MAGIC):], "<u4").reshape(2, -1)
    counts = np.zeros(size, np.uint32)
    counts[pairs[0]] = pairs[1]
    return counts
