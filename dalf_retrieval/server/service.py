"""The retrieval service behind the HTTP API, free of HTTP.

Concurrency: SQLite connections belong to the thread that opened them, so every worker
thread holds its own read-only ``RetrievalEngine`` (opened on its first job, reopened when
the index's database file is replaced). Queries run on ``workers`` threads; thumbnails,
listings, summaries and match views on ``io_workers`` others, so that a grid of thumbnails
never waits behind extractions. The DALF network is loaded once per index setting and
shared by every thread (its inference keeps no state); OpenCV detectors, cheap to make, are
made per thread. Each read-only engine picks up what another process (or this one's writer)
committed before each query (``RetrievalEngine._ready_to_query``).

Writes run one at a time on their own thread, each opening the index for writing (which
takes the engine's writer lock, refused with ``IndexLockedError`` while another process
holds it) and closing it after, so that the CLI can update the index while the server runs.
"""

from __future__ import annotations

import asyncio
import errno
import os
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TypeVar

import numpy as np

from dalf_model import load_dalf
from dalf_model.precisions import resolve_precision
from dalf_model.weights import cache_dir

from .. import grouping
from ..config import IndexConfig, QueryConfig
from ..engine import RetrievalEngine
from ..search import QueryResult
from ..index.directory import DB_FILE, FEATURES_DB, index_exists, index_state
from ..index.rows import ImageRow
from ..methods import DALFMethod, FeatureMethod, make_method
from ..scan import IMAGE_SUFFIXES, is_mask, row_file, scan_images
from .errors import ServiceError
from .limits import QueryQueue
from .security import inside, safe_folder
from .settings import ServerSettings
from .thumbnails import ThumbnailCache

T = TypeVar("T")
MAX_PAGE = 200  # images per listing page


@dataclass(frozen=True)
class Upload:
    """One uploaded file, checked: its safe name and bytes."""

    name: str
    data: bytes


class QueryCache:
    """The last ``capacity`` answered queries, by query id (least recent first out): the
    match view draws what each hit's own pass verified."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._entries: OrderedDict[str, QueryResult] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, result: QueryResult) -> str:
        query_id = uuid.uuid4().hex
        with self._lock:
            self._entries[query_id] = result
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        return query_id

    def get(self, query_id: str) -> QueryResult:
        with self._lock:
            result = self._entries.get(query_id)
            if result is not None:
                self._entries.move_to_end(query_id)
        if result is None:
            raise ServiceError(404, f"query {query_id} is no longer kept; run the query again")
        return result


def _identity(directory: Path) -> tuple[int, int] | None:
    """The index database file's (device, inode): it changes when the index is rebuilt anew."""
    version = _version(directory)
    return None if version is None else version[:2]


def _holds(path: Path, data: bytes) -> bool:
    """Whether ``path`` is a regular file with exactly ``data`` in it."""
    try:
        return path.is_file() and not path.is_symlink() and path.stat().st_size == len(data) and path.read_bytes() == data
    except OSError:
        return False


def _write_new(path: Path, data: bytes) -> None:
    """Write ``path``, which must not exist, so that it is never seen half-written: the bytes
    go to a hidden temporary name beside it (not an image name: no scan picks it up), then are
    linked into place, which fails if the name was taken meanwhile."""
    partial = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.uploading")
    try:
        with open(partial, "xb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.link(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def _version(directory: Path) -> tuple:
    """The index's two database files' identity and modification time (None where absent):
    a restored or repaired copy differs."""
    def identity(name: str) -> tuple | None:
        try:
            stat = (directory / name).stat()
        except OSError:
            return None
        return stat.st_dev, stat.st_ino, stat.st_mtime_ns, stat.st_size

    return identity(DB_FILE), identity(FEATURES_DB)


class _EnginePool:
    """Worker threads that each keep a read-only engine on the index."""

    def __init__(self, name: str, threads: int, open_engine: Callable[[], RetrievalEngine], directory: Path) -> None:
        self.executor = ThreadPoolExecutor(threads, thread_name_prefix=name)
        self._open, self._directory = open_engine, directory
        self._local = threading.local()

    def run(self, job: Callable[[RetrievalEngine], T]) -> asyncio.Future:
        """``job(engine)`` on a worker thread, as an awaitable."""
        return asyncio.wrap_future(self.executor.submit(self._call, job))

    def _call(self, job: Callable[[RetrievalEngine], T]) -> T:
        return job(self._engine())

    def _engine(self) -> RetrievalEngine:
        identity = _identity(self._directory)
        engine = getattr(self._local, "engine", None)
        if engine is not None and self._local.identity != identity:  # rebuilt from scratch, or deleted
            engine.close()
            engine = self._local.engine = None
        if engine is None:
            engine = self._open()
            self._local.engine, self._local.identity = engine, identity
        return engine

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)


class RetrievalService:
    """Queries, listings, thumbnails, match views and writes on one index directory."""

    def __init__(self, settings: ServerSettings, method: FeatureMethod | None = None) -> None:
        settings.validate()
        self.settings = settings = settings.with_defaults()
        self.directory = settings.index_dir
        config = self.index_config()  # read once: the workers and the model both follow it
        self.settings = settings = settings.with_workers_for(resolve_precision(config.precision))
        self._lock = threading.Lock()  # held while a model loads
        self._dalf: dict[tuple[str, int], DALFMethod] = {}
        self._local = threading.local()  # per-thread OpenCV methods
        if method is not None and method.engine_name == "dalf":
            self._dalf[(method.precision, method.top_k)] = method
        self._queries = QueryCache(settings.query_cache)
        self.queue = QueryQueue(settings.max_pending, settings.max_queued_bytes)  # queries queued or running
        self._summary: tuple[tuple, dict] | None = None
        self._per_change_cache: dict[str, tuple[tuple, object]] = {}  # kind -> (the change it was computed at, the answer)
        self._damage: tuple[tuple, str] | None = None  # the database file as it was when a request found it damaged, and why
        self.thumbnails = ThumbnailCache(settings.thumbnail_dir or cache_dir() / "thumbnails", settings.thumbnail_cache_bytes)
        self._search = _EnginePool("dalf-query", settings.workers, self._open_for_queries, self.directory)
        self._io = _EnginePool("dalf-io", settings.io_workers, lambda: RetrievalEngine.open(self.directory), self.directory)
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="dalf-write")
        if index_exists(self.directory):  # load the model now: the first query is not slow, bad weights fail at start
            self.method_for(config)

    # health --------------------------------------------------------------------------------
    def note_damage(self, reason: str) -> None:
        """A request found the index's databases damaged: health says so while those files stay."""
        self._damage = (_version(self.directory), reason)

    def index_state(self) -> str:
        """``directory.index_state``, or the damage a request found in the same database file
        (SQLite finds a damaged page only when a statement reads it)."""
        damage = self._damage
        if damage is not None and damage[0] == _version(self.directory):
            return damage[1]
        return index_state(self.directory)

    # methods and engines -------------------------------------------------------------------
    def index_config(self) -> IndexConfig:
        """The settings the index was built with (the defaults of a new one when absent)."""
        if not index_exists(self.directory):
            return replace(IndexConfig(), precision=resolve_precision(IndexConfig().precision))
        engine = RetrievalEngine.open(self.directory)
        try:
            return engine.config
        finally:
            engine.close()

    def method_for(self, config: IndexConfig) -> FeatureMethod:
        """The feature method of an index built with ``config``: DALF loaded once per
        precision and shared by all threads; an OpenCV detector per thread."""
        if config.method != "dalf":
            methods = self._local.__dict__.setdefault("methods", {})
            key = (config.method, config.top_k)
            if key not in methods:
                methods[key] = make_method(config.method, config.top_k)
            return methods[key]
        key = (resolve_precision(config.precision), config.top_k)
        with self._lock:
            if key not in self._dalf:
                self._dalf[key] = DALFMethod(load_dalf(self.settings.weights, precision=key[0]), top_k=key[1])
            return self._dalf[key]

    def _open_for_queries(self) -> RetrievalEngine:
        """A read-only engine with the shared method; where there is no index, opening says
        so before any model is loaded (loading one would be for nothing, and minutes for int8)."""
        method = self.method_for(self.index_config()) if index_exists(self.directory) else None
        return RetrievalEngine.open(self.directory, feature_method=method)

    def close(self) -> None:
        """Stop the worker threads (jobs not started are dropped)."""
        self._search.close()
        self._io.close()
        self._writer.shutdown(wait=False, cancel_futures=True)

    # reading -------------------------------------------------------------------------------
    async def query(
        self, decode: Callable[[], tuple[np.ndarray, np.ndarray | None]], config: QueryConfig, itself: bytes | None = None,
        held_bytes: int = 0,
    ) -> tuple[str, QueryResult]:
        """The engine's answer to the image (RGB array) and optional mask (bool array) that
        ``decode`` gives, with the id the match view knows it by; ``decode`` runs when a worker
        takes the query, so that a waiting query holds only its ``held_bytes`` of upload, and
        a full queue (``max_pending`` queries, or ``max_queued_bytes`` of uploads) is refused
        with 503 and Retry-After. ``itself``: the uploaded file (``exclude_self``)."""
        config.validate()
        with self.queue.admitted(held_bytes):
            def job(engine: RetrievalEngine) -> tuple[str, QueryResult]:
                pixels, mask = decode()
                result = engine.query(pixels, config, mask=mask, itself=itself)
                return self._queries.put(result), result

            return await self._search.run(job)

    async def matches(self, query_id: str, image_id: int) -> dict:
        """The correspondences between a recent query and an indexed image: for a hit, those
        its own pass verified (the same count as the hit's ``verified``), else verified now."""
        result = self._queries.get(query_id)

        def job(engine: RetrievalEngine) -> dict:
            row = self._row(engine, image_id)
            try:
                _, stored = engine.stored(image_id)
            except FileNotFoundError:
                raise ServiceError(404, f"{row['path']}: no stored features (checking the index tells why)") from None
            in_query, in_image = result.matches_for(image_id, stored)
            points = np.concatenate([in_query, in_image], axis=1)
            return {
                "query_id": query_id, "image_id": image_id, "path": row["path"], "verified": len(points),
                "query_size": [result.features.image_size[1], result.features.image_size[0]],
                "image_size": [row["width"], row["height"]],
                "query_keypoints": len(result.features), "image_keypoints": len(stored),
                "matches": np.round(points, 2).tolist(),
            }

        return await self._io.run(job)

    @staticmethod
    def _row(engine: RetrievalEngine, image_id: int) -> dict:
        row = engine.image(image_id)
        if row is None:
            raise ServiceError(404, f"no indexed image with id {image_id}")
        return row

    async def image(self, image_id: int) -> dict:
        """One indexed image's description."""
        return await self._io.run(lambda engine: _described(self._row(engine, image_id)))

    async def images(self, after: int, limit: int, label: str | None, search: str | None) -> dict:
        """A page of indexed images by id after ``after`` (keyset pagination: as fast on
        page 1,000 as on page 1), optionally of one label or with ``search`` in the path."""
        limit = max(1, min(limit, MAX_PAGE))

        def job(engine: RetrievalEngine) -> dict:
            rows, total = engine.page(after, limit + 1, label, search)
            page = [_described(r) for r in rows[:limit]]
            return {"images": page, "next": page[-1]["id"] if len(rows) > limit else None, "total": total}

        return await self._io.run(job)

    async def thumbnail(self, image_id: int, size: int) -> bytes:
        """A JPEG of an indexed image, its longer side at most ``size`` (cached)."""

        def job(engine: RetrievalEngine) -> bytes:
            row = self._row(engine, image_id)
            try:
                return self.thumbnails.get(Path(row_file(row)), size)
            except FileNotFoundError:
                raise ServiceError(404, f"{row['path']}: the file is no longer there") from None

        return await self._io.run(job)

    async def summary(self) -> dict:
        """The index's summary (as ``dalf-retrieve info``), computed once per change."""
        state = index_state(self.directory)
        if state != "ready":
            return {"directory": str(self.directory), "state": state}

        def job(engine: RetrievalEngine) -> dict:
            key = (_identity(self.directory), engine.generation())
            cached = self._summary
            if cached is None or cached[0] != key:
                summary = {"state": "ready", **engine.summary(), "roots": engine.roots(2)}
                self._summary = cached = (key, summary)
            return cached[1]

        return await self._io.run(job)

    async def groups(self, min_size: int) -> dict:
        """The collection's groups of views (``grouping``), computed once per change and size."""

        def answer(engine: RetrievalEngine) -> dict:
            images = {image.id: image for image in engine.images()}
            return grouping.described(images, grouping.groups(images, engine.links(), min_size))

        return await self._per_change(("groups", min_size), answer)

    async def unlabelled_objects(self) -> dict[int, str]:
        """The object of each grouped image without a folder (``grouping.unlabelled_objects``), once per change."""
        return await self._per_change(("unlabelled",), lambda engine: grouping.unlabelled_objects(
            {image.id: image.path for image in engine.images()}, engine.links()))

    async def _per_change(self, what: tuple, compute: Callable[[RetrievalEngine], T]) -> T:
        """``compute(engine)``, kept until the index changes (the last answer of each kind)."""

        def job(engine: RetrievalEngine) -> T:
            key = (_identity(self.directory), engine.generation(), what)
            cached = self._per_change_cache.get(what[0])
            if cached is None or cached[0] != key:
                self._per_change_cache[what[0]] = cached = (key, compute(engine))
            return cached[1]

        return await self._io.run(job)

    def collection(self, engine: RetrievalEngine | None) -> Path:
        """The folder uploads go to: the configured one, else the index's only root."""
        if self.settings.collection is not None:
            return self.settings.collection
        roots = engine.roots(2) if engine is not None else []
        if len(roots) != 1:
            why = "the index has images under several folders" if roots else "the index has no images yet"
            raise ServiceError(409, f"no collection folder to add to: {why}, and the server was started without one")
        return Path(roots[0])

    # writing -------------------------------------------------------------------------------
    async def _write(self, job: Callable[[RetrievalEngine], T], create: bool = False) -> T:
        """``job(engine)`` with the index open for writing, one write at a time; ``create``
        makes the index (with the default settings) when there is none yet."""
        if self.settings.read_only:
            raise ServiceError(403, "this server is read-only")

        def run() -> T:
            if not create and not index_exists(self.directory):
                raise ServiceError(503, f"{self.directory}: no index here yet")
            method = self.method_for(self.index_config())
            engine = (RetrievalEngine.open_or_create(self.directory, feature_method=method) if create
                      else RetrievalEngine.open(self.directory, feature_method=method, read_only=False))
            try:
                return job(engine)
            finally:
                engine.close()

        return await asyncio.wrap_future(self._writer.submit(run))

    async def add_uploads(self, uploads: list[Upload], folder: str) -> dict:
        """Write uploaded images (and ``<stem>.mask.png`` masks) into ``folder`` of the
        collection and index them; a name that exists there already is refused (409) unless
        it holds these very bytes (a try cut short before it was indexed: indexed now), and
        an upload the engine skips (a duplicate, unreadable) or that has no keypoints is
        deleted again."""
        names = [u.name for u in uploads]
        if len(set(names)) != len(names):
            raise ServiceError(400, "two uploaded files have the same name")
        stems = {Path(n).stem for n in names if not is_mask(Path(n))}
        for name in names:
            if is_mask(Path(name)) and name[: -len(".mask.png")] not in stems:
                raise ServiceError(400, f"{name}: a mask needs its image in the same upload")
            if not is_mask(Path(name)) and Path(name).suffix.lower() not in IMAGE_SUFFIXES:
                raise ServiceError(415, f"{name}: not an image file name ({', '.join(sorted(IMAGE_SUFFIXES))})")

        def job(engine: RetrievalEngine) -> dict:
            root = self.collection(engine)
            target = safe_folder(root, folder)
            paths = [target / name for name in names]
            there = {p for p, u in zip(paths, uploads) if _holds(p, u.data)}  # an earlier try of this upload, cut short
            clash = next((p for p in paths if os.path.lexists(p) and p not in there), None)
            if clash is not None:
                raise ServiceError(409, f"{clash.relative_to(root).as_posix()}: a file of that name is in the collection already")
            target.mkdir(parents=True, exist_ok=True)
            written = []
            try:
                for path, upload in zip(paths, uploads):
                    if path not in there:
                        _write_new(path, upload.data)
                        written.append(path)
            except OSError as err:
                for path in written:
                    path.unlink(missing_ok=True)
                raise ServiceError(507 if err.errno == errno.ENOSPC else 500, f"cannot write into the collection ({err.strerror})") from None
            images = [p for p in paths if not is_mask(p)]
            report = engine.add(images, root=root)
            featureless = [key for key in report.added if engine.image_at(root, key)["n_keypoints"] == 0]
            if featureless:  # nothing to match it by: an upload nobody could ever find, refused as a skip
                engine.remove([root / key for key in featureless], keep_out=False)
                report.added = [key for key in report.added if key not in featureless]
                report.skipped.update({key: "no keypoints: nothing in it to match" for key in featureless})
            for key in report.skipped:  # not indexed: not left behind either
                (root / key).unlink(missing_ok=True)
                (root / key).with_name(Path(key).stem + ".mask.png").unlink(missing_ok=True)
            return _add_summary(engine, root, report)

        return await self._write(job, create=self.settings.collection is not None)

    async def add_paths(self, requested: list[str]) -> dict:
        """Index image files, or every image under folders, already in the collection."""
        if not requested:
            raise ServiceError(400, "no paths given")

        def job(engine: RetrievalEngine) -> dict:
            root = self.collection(engine)
            real_root, files, seen = root.resolve(), [], set()
            for text in requested:
                path = inside(root, text)
                if path.resolve() in seen:  # a path given twice (or a folder and its own path) is scanned once
                    continue
                seen.add(path.resolve())
                if path.is_dir():
                    files += [e.path for e in scan_images(path) if e.path.resolve().is_relative_to(real_root)]
                elif path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES and not is_mask(path):
                    files.append(path)
                elif path.exists():
                    raise ServiceError(415, f"{text}: not an image file")
                else:
                    raise ServiceError(404, f"{text}: no such file or folder in the collection")
            return _add_summary(engine, root, engine.add(list(dict.fromkeys(files)), root=root))

        return await self._write(job, create=self.settings.collection is not None)

    async def remove(self, image_id: int) -> dict:
        """Forget an indexed image (its file stays where it is)."""

        def job(engine: RetrievalEngine) -> dict:
            row = self._row(engine, image_id)
            return {"removed": engine.remove([row_file(row)])}

        return await self._write(job)


def _described(row: ImageRow) -> dict:
    """An image row as the API shows it."""
    return {
        "id": row["id"], "path": row["path"], "absolute_path": row_file(row), "label": row["label"],
        "width": row["width"], "height": row["height"], "keypoints": row["n_keypoints"], "indexed_at": row["indexed_at"],
    }


def _add_summary(engine: RetrievalEngine, root: Path, report) -> dict:
    """What an add did, with the ids of the images added."""
    added = [engine.image_at(root, key) for key in report.added]
    return {
        "added": [_described(row) for row in added if row is not None],
        "unchanged": report.unchanged,
        "skipped": report.skipped,
    }
