"""Per-image local features, keyed by the image's content hash (identical files share one
entry), in one SQLite database beside the index's: ``features.sqlite``, one row per sha256
holding one blob (``encode_features``). Millions of images make one file, not millions, and
a shortlist's features are as many indexed lookups.

The database is WAL, so readers (queries, other processes) read while the one writer writes;
each ``save_many`` is one transaction. ``synchronous = FULL``: a commit is fsynced before it
returns. NORMAL would already survive a killed process (a commit is in the WAL the moment it
returns) and keep the file consistent on power loss, but could then lose the last commits,
while ``index.sqlite`` may have kept image rows committed after them: with FULL, the engine's
order (features first, then the image rows) holds across both files whatever stops the
machine. It costs one fsync per batch of images the engine commits together.
``auto_vacuum = INCREMENTAL`` and an incremental vacuum after each removal hand freed pages
back to the file system (the file shrinks at the next checkpoint), instead of leaving them
on a free list.

An index that stores compact re-ranking data (``codec``) writes layout 2 blobs: the best
keypoints only, positions in 16 bits, descriptors as codes of the index's codec (the file
``codec-<ident>.npz`` beside the database, named in each blob's header) or as bits. Both
layouts are read whatever the index stores now, so a conversion cut short leaves a mix that
works.
"""

from __future__ import annotations

from collections.abc import Callable

import errno
import sqlite3
import struct
from pathlib import Path

import numpy as np

from dalf_model import Features

from ..atomic import write_atomically
from ..errors import DamagedIndexError, RetrievalError
from . import guarded_sqlite
from .codec import Codec, codec_file_name
from .directory import FEATURES_DB, UNREADABLE_ERRORS
from ..results import Progress, Stage
from .rows import ImageRow
from .store import connect_read_only

MAGIC, LAYOUT, COMPACT_LAYOUT = b"DRFT", 1, 2
HEADER = struct.Struct("<4sBcHI")  # magic, layout, descriptor tag, descriptor size, keypoints
COMPACT_HEADER = struct.Struct("<IIII")  # codec ident (0: none, bits), keypoints extracted, width, height
FLOAT16, BITS, CODES = b"e", b"?", b"q"  # half floats; 0/1 descriptors (ORB, AKAZE) as packed bits, exactly; codec codes
POSITION_STEPS = 65535  # a compact keypoint's x (y) is stored as round(x / width * POSITION_STEPS)
COMPACT_CHUNK = 200  # rows rewritten a transaction when an index turns compact
WAL_LIMIT = 64 << 20  # bytes a WAL grown while readers held checkpoints back is cut back to


def encode_features(keypoints: np.ndarray, scores: np.ndarray, descriptors: np.ndarray) -> bytes:
    """One image's blob: the header, then keypoints (N x 2 float32, little-endian), scores
    (N float32), descriptors (N x D: float16, or bits when every value is 0 or 1)."""
    count, size = descriptors.shape
    if keypoints.shape != (count, 2) or scores.shape != (count,):
        raise ValueError(f"keypoints {keypoints.shape}, scores {scores.shape} and descriptors {descriptors.shape} disagree")
    binary = bool(np.isin(descriptors, (0, 1)).all())
    packed = np.packbits(descriptors.astype(np.uint8), axis=1) if binary else descriptors.astype("<f2")
    return b"".join([
        HEADER.pack(MAGIC, LAYOUT, BITS if binary else FLOAT16, size, count),
        keypoints.astype("<f4").tobytes(), scores.astype("<f4").tobytes(), packed.tobytes(),
    ])


def encode_compact(features: Features, codec: Codec) -> bytes:
    """One image's compact blob (layout 2, ``compact_blob``): its ``codec.keypoints``
    best-scoring keypoints, their descriptors as the codec's codes (as bits when binary).
    No scores: re-ranking does not use them."""
    keep = np.sort(np.argsort(-features.scores, kind="stable")[: codec.keypoints])
    descriptors = features.descriptors[keep]
    binary = bool(np.isin(descriptors, (0, 1)).all())
    payload = np.packbits(descriptors.astype(np.uint8), axis=1) if binary else codec.encode(descriptors.astype(np.float32))
    return compact_blob(features.keypoints[keep], payload, 0 if binary else codec.ident, features.descriptors.shape[1],
                        len(features), features.image_size)


def compact_blob(
    keypoints: np.ndarray, payload: np.ndarray, ident: int, dims: int, extracted: int, image_size: tuple[int, int],
) -> bytes:
    """A compact blob: the header, the codec's ``ident`` (0: ``payload`` is packed bits of
    ``dims``-d binary descriptors, else N x code bytes codes of codec ``ident``), the
    keypoints ``extracted`` and the image's size, then the N keypoints (N x 2 uint16,
    relative to the image's size: ``POSITION_STEPS``) and the payload."""
    height, width = image_size
    extent = np.array([max(width, 1), max(height, 1)], np.float64)
    positions = np.clip(np.rint(keypoints / extent * POSITION_STEPS), 0, POSITION_STEPS).astype("<u2")
    return b"".join([
        HEADER.pack(MAGIC, COMPACT_LAYOUT, CODES if ident else BITS, dims, len(keypoints)),
        COMPACT_HEADER.pack(ident, extracted, width, height), positions.tobytes(), np.ascontiguousarray(payload, np.uint8).tobytes(),
    ])


def blob_codec(blob: bytes) -> int | None:
    """The codec ident a compact blob needs (0: none), or None for a full-layout blob."""
    if len(blob) >= HEADER.size + COMPACT_HEADER.size and blob[4] == COMPACT_LAYOUT:
        return COMPACT_HEADER.unpack_from(blob, HEADER.size)[0]
    return None


def _decode_compact(blob: bytes, tag: bytes, size: int, count: int, codec_for) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    ident, extracted, width, height = COMPACT_HEADER.unpack_from(blob, HEADER.size)
    codec = codec_for(ident) if tag == CODES else None
    row = (size + 7) // 8 if tag == BITS else codec.code_bytes
    start = HEADER.size + COMPACT_HEADER.size
    if len(blob) != start + count * (4 + row):
        raise ValueError(f"{len(blob)} bytes, the header promises {start + count * (4 + row)}")
    positions = np.frombuffer(blob, "<u2", 2 * count, start).reshape(count, 2).astype(np.float64)
    keypoints = (positions / POSITION_STEPS * np.array([width, height], np.float64)).astype(np.float32)
    data = np.frombuffer(blob, np.uint8, count * row, start + 4 * count).reshape(count, row)
    descriptors = np.unpackbits(data, axis=1, count=size).astype(np.float32) if tag == BITS else codec.decode(data)
    return keypoints, np.full(count, np.nan, np.float32), descriptors, extracted


def decode_features(blob: bytes, codec_for=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(keypoints, scores, float32 descriptors, keypoints extracted) of a blob; ValueError
    for one that is not. ``codec_for(ident)`` gives the codec a compact blob's codes need;
    a compact blob's scores are NaN and its keypoints the best of those extracted."""
    if not isinstance(blob, bytes) or len(blob) < HEADER.size:
        raise ValueError(f"a {type(blob).__name__} of length {len(blob)}, not a blob with its header")
    magic, layout, tag, size, count = HEADER.unpack_from(blob)
    if magic == MAGIC and layout == COMPACT_LAYOUT and tag in (BITS, CODES) and len(blob) >= HEADER.size + COMPACT_HEADER.size:
        if tag == CODES and codec_for is None:
            raise ValueError("a compact blob, and no codec to decode it with")
        return _decode_compact(blob, tag, size, count, codec_for)
    if magic != MAGIC or layout != LAYOUT or tag not in (FLOAT16, BITS):
        raise ValueError(f"not a features blob of layout {LAYOUT} or {COMPACT_LAYOUT} (header {blob[:HEADER.size].hex()})")
    row = (size + 7) // 8 if tag == BITS else 2 * size
    if len(blob) != HEADER.size + count * (12 + row):
        raise ValueError(f"{len(blob)} bytes, the header promises {HEADER.size + count * (12 + row)}")
    keypoints = np.frombuffer(blob, "<f4", 2 * count, HEADER.size).reshape(count, 2).astype(np.float32)
    scores = np.frombuffer(blob, "<f4", count, HEADER.size + 8 * count).astype(np.float32)
    data = np.frombuffer(blob, np.uint8, count * row, HEADER.size + 12 * count).reshape(count, row)
    if tag == BITS:
        descriptors = np.unpackbits(data, axis=1, count=size).astype(np.float32)
    else:
        descriptors = data.view("<f2").astype(np.float32)
    return keypoints, scores, descriptors, count


def _as_stored(descriptors: np.ndarray) -> np.ndarray:
    """Descriptors as a full-layout blob stores them: float16-rounded, or bits exactly."""
    if np.isin(descriptors, (0, 1)).all():
        return descriptors.astype(np.float32)
    return descriptors.astype("<f2").astype(np.float32)


def _give_back_free_pages(db: sqlite3.Connection) -> None:
    """Hand the database's free pages back to the file system, in the caller's transaction
    or one begun here, which the caller's ``with db`` commits: outside one, every page was
    its own commit (40 s for 5,000 pages, against 0.2 s in one)."""
    (free,) = db.execute("pragma freelist_count").fetchone()
    if free and not db.in_transaction:
        db.execute("begin")
    for _ in range(free):  # Python's sqlite3 runs the pragma one page per call
        db.execute("pragma incremental_vacuum(1)")


def _create(path: Path) -> None:
    """An empty features database at ``path`` (auto_vacuum can only be chosen before the first
    table). The table is committed through the rollback journal, into the file itself, and
    only then is the file switched to WAL: a table committed in WAL mode lives in the ``-wal``
    file until a checkpoint, which a full disk fails silently at close, leaving a file without
    it under the final name and the WAL orphaned under the temporary one."""
    db = sqlite3.connect(path)
    try:
        db.execute("pragma auto_vacuum = incremental")
        db.execute("create table features (id integer primary key, sha256 text not null unique, data blob not null)")
        db.commit()
        db.execute("pragma journal_mode = wal")
    finally:
        db.close()
        for companion in ("-journal", "-wal", "-shm"):  # empty (nothing was written in WAL mode) or of a failed write
            path.with_name(path.name + companion).unlink(missing_ok=True)


class FeatureStore:
    """The stored features of the index in ``directory``; ``read_only`` never writes."""

    def __init__(self, directory: Path, read_only: bool = False, indexed: Callable[[], bool] = lambda: False) -> None:
        self.database = directory / FEATURES_DB
        self.read_only = read_only
        self._indexed = indexed  # whether the index has images, so that this database must exist
        self._recreating = False
        self.codec: Codec | None = None  # what new features are stored with (None: in full)
        self._codecs: dict[int, Codec] = {}
        self._db: sqlite3.Connection | None = None

    def use_codec(self, codec: Codec | None) -> None:
        """Store new features with ``codec`` (None: in full)."""
        self.codec = codec
        if codec is not None:
            self._codecs[codec.ident] = codec

    def codec_for(self, ident: int) -> Codec:
        """The codec ``ident`` (``codec-<ident>.npz`` beside the database), loaded once."""
        if ident not in self._codecs:
            path = self.database.with_name(codec_file_name(ident))
            try:
                self._codecs[ident] = Codec.load(path)
            except UNREADABLE_ERRORS as err:
                problem = "is missing" if isinstance(err, FileNotFoundError) else f"is unreadable ({type(err).__name__})"
                raise DamagedIndexError(f"{path}: the codec of the stored features {problem}") from None
        return self._codecs[ident]

    def _connection(self, create: bool = False) -> sqlite3.Connection | None:
        """The database, opened on first use; None while it does not exist (no writer has
        stored features in the index yet). ``create`` makes it, complete, under a
        temporary name first, so that no reader ever sees a half-made one."""
        if self._db is None:
            if not self.database.exists():
                if not self._recreating and self.lost():
                    raise DamagedIndexError(f"{self.database}: missing, and with it the stored features of the indexed images",
                                            remedy="repair")
                if not create:
                    return None
                for stale in ("-wal", "-shm"):  # of a database deleted behind the index's back: never replayed onto this one
                    self.database.with_name(self.database.name + stale).unlink(missing_ok=True)
                try:
                    write_atomically(self.database, _create)
                except sqlite3.DatabaseError as err:  # a full disk, as below
                    raise self._open_error(err) from None
            try:
                db = connect_read_only(self.database) if self.read_only else guarded_sqlite.connect(self.database)
                if not self.read_only:
                    db.execute("pragma synchronous = full")  # why: the module's docstring
                    db.execute(f"pragma journal_size_limit = {WAL_LIMIT}")
                db.execute("select 1 from features limit 1").fetchall()
            except sqlite3.DatabaseError as err:
                raise self._open_error(err) from None
            self._db = db
        return self._db

    def _open_error(self, err: sqlite3.DatabaseError) -> Exception:
        """Why the database did not open: no room (for the database, or for the WAL's
        shared-memory file, which SQLite calls a "disk I/O error"), damage, or the file
        system's refusal."""
        if guarded_sqlite.is_full(err):
            return OSError(errno.ENOSPC, f"{self.database}: no room on the disk ({err})")
        if isinstance(err, sqlite3.OperationalError) and "no such table" not in str(err):
            return RetrievalError(f"{self.database}: cannot open the features database ({err})")
        return DamagedIndexError(f"{self.database}: damaged or not a features database ({err})")

    def save(self, sha256: str, features: Features) -> Features:
        """``save_many`` of one image."""
        return self.save_many([(sha256, features)])[0]

    def save_many(self, items: list[tuple[str, Features]]) -> list[Features]:
        """Store each (sha256, features), replacing any stored for that sha256, in one
        transaction committed when it returns; returns the features as stored (descriptors
        rounded to float16), so what the caller quantises is what later reads give back."""
        codec = self.codec
        if codec is None:
            blobs = [(sha256, encode_features(f.keypoints, f.scores, f.descriptors)) for sha256, f in items]
        else:
            blobs = [(sha256, encode_compact(f, codec)) for sha256, f in items]
        self.save_blobs(blobs)
        if codec is not None:  # all of them, rounded as a full store would: what the histograms are made of
            return [Features(f.keypoints, f.scores, _as_stored(f.descriptors), f.image_size) for _, f in items]
        return [Features(*decode_features(blob)[:3], f.image_size) for (_, blob), (_, f) in zip(blobs, items)]

    def compact_all(self, sizes: dict[str, tuple[int, int]], progress: Progress | None = None) -> int:
        """Rewrite with ``codec`` every full-layout row of an image in ``sizes`` (sha256 ->
        its (height, width)), ``COMPACT_CHUNK`` rows a transaction, then give the space back;
        returns the rows rewritten. A run cut short leaves both layouts, which read alike,
        and the next run goes on."""
        db = self._connection()
        if db is None or self.codec is None:
            return 0
        (total,) = db.execute("select count(*) from features").fetchone()
        done, last, rewritten = 0, -1, 0
        while rows := db.execute("select id, sha256, data from features where id > ? order by id limit ?", (last, COMPACT_CHUNK)).fetchall():
            changed = [
                (encode_compact(Features(*decode_features(blob)[:3], sizes[sha]), self.codec), row_id)
                for row_id, sha, blob in rows if sha in sizes and blob_codec(blob) is None
            ]
            with db:
                db.executemany("update features set data = ? where id = ?", changed)
            rewritten += len(changed)
            done, last = done + len(rows), rows[-1][0]
            if progress:
                progress(done, total, Stage("compacting the stored features"))
        with db:
            _give_back_free_pages(db)
        return rewritten

    def _read(self, sha256: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(keypoints, scores, float32 descriptors, keypoints extracted) of an image's row;
        FileNotFoundError when there is none (never stored, or removed meanwhile)."""
        db = self._connection()
        rows = db.execute("select data from features where sha256 = ?", (sha256,)).fetchall() if db else []
        if not rows:
            raise FileNotFoundError(errno.ENOENT, f"{self.database}: no features stored for {sha256}")
        try:
            return decode_features(rows[0][0], self.codec_for)
        except ValueError as err:
            raise ValueError(f"{self.database}: the features of {sha256} are damaged: {err}") from None

    def load(self, sha256: str, image_size: tuple[int, int]) -> Features:
        """The stored features of an image whose pixels were ``image_size`` (height, width)."""
        return self.load_counted(sha256, image_size)[0]

    def load_counted(self, sha256: str, image_size: tuple[int, int]) -> tuple[Features, int]:
        """The same, and how many keypoints were extracted (more than stored when compact)."""
        keypoints, scores, descriptors, extracted = self._read(sha256)
        return Features(keypoints, scores, descriptors, image_size), extracted

    def of_row(self, row: ImageRow) -> Features:
        """The stored features of an indexed image's row (OSError: they are lost)."""
        return self.load(row["sha256"], (row["height"], row["width"]))

    def of_row_or_empty(self, row: ImageRow) -> Features:
        """The same, or none when they are gone (removed by a writer since)."""
        try:
            return self.of_row(row)
        except OSError:
            return Features.empty((row["height"], row["width"]))

    def descriptors(self, sha256: str) -> np.ndarray:
        """An image's stored descriptors as float32."""
        return self._read(sha256)[2]

    def remove(self, sha256: str) -> None:
        """Delete an image's features and give the space back."""
        db = self._connection()
        if db is not None:
            with db:
                db.execute("delete from features where sha256 = ?", (sha256,))
                _give_back_free_pages(db)

    def unused(self, used: set[str]) -> list[str]:
        """The sha256s of the stored rows no image in ``used`` (sha256s) needs."""
        db = self._connection()
        stored = {sha for (sha,) in db.execute("select sha256 from features")} if db else set()
        return sorted(stored - used)

    def blob(self, sha256: str) -> bytes | None:
        """An image's stored blob as it is (None: no row)."""
        db = self._connection()
        row = db.execute("select data from features where sha256 = ?", (sha256,)).fetchone() if db else None
        return None if row is None else row[0]

    def save_blobs(self, blobs: list[tuple[str, bytes]]) -> None:
        """Store blobs (sha256, ``encode_features`` or ``compact_blob``), replacing any stored
        for those sha256s, in one transaction committed when it returns (``save_many``'s, and
        the scale benchmark's synthetic collection)."""
        db = self._connection(create=True)
        with db:
            db.executemany("insert into features (sha256, data) values (?, ?) on conflict (sha256) do update set data = excluded.data", blobs)

    def stored_bytes(self) -> tuple[int, int]:
        """(rows, bytes of their blobs) in the database."""
        db = self._connection()
        return tuple(db.execute("select count(*), coalesce(sum(length(data)), 0) from features").fetchone()) if db else (0, 0)

    def require(self) -> None:
        """Raise ``DamagedIndexError`` unless the database is sound or not made yet: what a
        query or an update checks first, so that lost features never pass for none."""
        self._connection()

    def lost(self) -> bool:
        """Whether the database is gone although the index has images (deleted behind its back)."""
        return self._db is None and not self.database.exists() and self._indexed()

    def recreate(self) -> None:
        """Let a repair make the database anew after it was lost (``lost``)."""
        self._recreating = True

    def integrity(self) -> list[str]:
        """SQLite's integrity check of the database: ["ok"] when sound (or not made yet)."""
        try:
            db = self._connection()
        except (OSError, RetrievalError) as err:
            return [str(err)]
        try:
            return [line for (line,) in db.execute("pragma integrity_check")] if db else ["ok"]
        except guarded_sqlite.DamagedDatabaseError as err:
            return [err.reason]

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
