"""``RetrievalEngine``: build, update and query a Bag-of-Visual-Words index of local
features (DALF by default, or any method of ``methods``). A facade: each operation is one
call into the module that owns it, and its parts stay its own (``parts()`` hands them only
to ``check`` and the scale benchmark). An index directory holds ``index.sqlite``
(``index.store``), ``vocabulary-<hash>.npy`` and ``vectors-<seq>.*`` (``index.first_stage``),
``features.sqlite`` (``index.features_store``) and the writer's ``index.lock``
(``index.directory``). Images come in through ``ingest`` and go through ``removal``; every
interface's queries run through ``query`` (``search``)."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from collections.abc import Collection, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from dalf_model import Features

from . import describe, removal
from .config import IndexConfig, QueryConfig
from .errors import IncompatibleIndexError, RetrievalError
from .index.directory import index_exists
from .index.features_store import FeatureStore
from .check import Finding, check_index
from .index.compaction import Compaction
from .index.parts import IndexParts
from .index.first_stage import FirstStage
from .index.rows import ImageRow
from .index.snapshot import Snapshot, take_snapshot
from .index.vocabulary import Quantiser
from .ingest import Ingest
from .linking import Linker
from .methods import FeatureMethod, bounded_features
from .opening import MethodSource, Opened, built_with, check_options, create_index, load_method, open_index
from .results import AddReport, FolderScan, Hit, IndexedImage, Progress, RemovedImage
from .scan import ImageEntry, row_file
from .search import QueryRequest, QueryResult, Search, query_input

__all__ = ["AddReport", "FolderScan", "Hit", "IndexConfig", "IndexedImage", "QueryConfig", "QueryResult", "RemovedImage", "RetrievalEngine"]


class RetrievalEngine:
    """An index directory and the operations on it."""

    def __init__(self, opened: Opened, weights: str | os.PathLike | None = None):
        self.directory, self._store, self.config, self.read_only = opened.directory, opened.store, opened.config, opened.read_only
        self.weights = weights  # the DALF checkpoint the method is loaded from (None: resolved as load_dalf does)
        self._method = opened.method
        self._lock = opened.lock
        self._features = FeatureStore(self.directory, self.read_only, lambda: self._store.totals()[0] > 0)
        self._first_stage = FirstStage(self.directory, self._store, self._features, self.config, self.read_only)
        self._compaction = Compaction(self.directory, self._store, self._features, self._first_stage, self.config, self.read_only)
        self._linker = Linker(self._store, self._first_stage, self._features.of_row, self._features.of_row_or_empty, self.config.links)
        self._ingest = Ingest(self.directory, self._store, self._features, self._first_stage, self._compaction, self._linker, self.extract)
        self._search = Search(self._store, self._first_stage, self._features.of_row_or_empty, self.extract, bool(self.config.links),
                              self.config.max_side, self.config.method)

    @classmethod
    def create(
        cls, directory: str | os.PathLike, config: IndexConfig = IndexConfig(), feature_method: MethodSource = None,
        weights: str | os.PathLike | None = None,
    ) -> RetrievalEngine:
        """Create a new, empty index in ``directory``; ``feature_method`` (a loaded feature
        method or DALF extractor) saves loading the one ``config`` names, from the DALF
        checkpoint ``weights`` (default: resolved as ``load_dalf`` does)."""
        return cls(create_index(Path(directory), config, feature_method, weights), weights)

    @classmethod
    def open(
        cls, directory: str | os.PathLike, feature_method: MethodSource = None, read_only: bool = True,
        weights: str | os.PathLike | None = None,
    ) -> RetrievalEngine:
        """Open an existing index; ``read_only`` (the default) never writes to it. A given
        ``feature_method`` must be the one the index was built with; else it is loaded on
        first use, a DALF one from the checkpoint ``weights`` (default: as ``load_dalf``)."""
        return cls(open_index(Path(directory), feature_method, read_only), weights)

    @classmethod
    def open_or_create(
        cls, directory: str | os.PathLike, feature_method: MethodSource = None, weights: str | os.PathLike | None = None,
        **options: object,
    ) -> RetrievalEngine:
        """Open the index in ``directory`` for writing, or create it. ``options`` are
        ``IndexConfig`` fields; for an existing index they must agree with its own."""
        if not index_exists(Path(directory)):
            return cls.create(directory, IndexConfig(**options), feature_method, weights)
        engine = cls.open(directory, feature_method, read_only=False, weights=weights)
        try:
            check_options(engine.config, options, engine.directory)
            return engine
        except IncompatibleIndexError:
            engine.close()
            raise

    @property
    def method(self) -> FeatureMethod:
        """The feature method, loaded on first use and checked against the index's."""
        if self._method is None:
            self._method = load_method(self.config, self._store, self.directory, self.weights)
        return self._method

    def extract(self, pixels: np.ndarray, mask: str | os.PathLike | np.ndarray | None, top_k: int | None = None) -> Features:
        """The index's features of an image: inside the mask shrunk by ``mask_margin``, none
        within ``border_margin`` of the border, at most ``max_side``; ``top_k`` keypoints
        (default: the index's)."""
        method = self.method if top_k is None else self.method.with_top_k(top_k)
        return bounded_features(method, pixels, mask, self.config.mask_margin, self.config.max_side, self.config.border_margin)

    # the vocabulary and vectors (``first_stage``) ------------------------------------------
    @property
    def quantiser(self) -> Quantiser | None:
        """The vocabulary the stored histograms were made with (None before the first)."""
        return self._first_stage.quantiser

    def rebuild_vocabulary(self, progress: Progress | None = None) -> None:
        """Train the vocabulary from the stored features and re-histogram every image."""
        self._writable()
        self._first_stage.retrain(progress)

    def compact(self, stored_features: str = "compact", progress: Progress | None = None) -> int:
        """Make the stored features compact re-ranking data (``index.compaction``); images rewritten."""
        self._writable()
        rewritten = self._compaction.convert(stored_features, progress)
        self.config = replace(self.config, stored_features=stored_features)
        return rewritten

    # adding and removing (``ingest``, ``removal``) ----------------------------------------
    def add(self, paths: Iterable[str | os.PathLike], root: str | os.PathLike | None = None, progress: Progress | None = None) -> AddReport:
        """Index image files (masks ``<stem>.mask.png`` beside them are used); unchanged
        files are skipped, changed ones re-indexed. Keys are relative to ``root`` (default:
        the common folder of the files)."""
        self._writable()
        return self._ingest.add_files(paths, root, progress)

    def index_folder(
        self, folder: str | os.PathLike, prune: bool = True, progress: Progress | None = None,
        exclude: Sequence[str] = (), include_removed: bool = False,
    ) -> AddReport:
        """Index every image under ``folder`` ``scan_folder`` keeps; ``prune`` forgets files gone."""
        self._writable()
        return self._ingest.index_folder(folder, prune, progress, exclude, include_removed)

    def scan_folder(self, folder: str | os.PathLike, exclude: Sequence[str] = (), include_removed: bool = False) -> FolderScan:
        """The images under ``folder`` an update indexes (``Ingest.scan_folder``)."""
        return self._ingest.scan_folder(folder, exclude, include_removed)

    def prune(self, scan: FolderScan, save: bool = True) -> list[str]:
        """Forget the files under the scanned root that are gone (``Ingest.prune``); their keys."""
        self._writable()
        return self._ingest.prune(scan, save)

    def add_features(
        self, entries: list[ImageEntry], features: dict[str, Features], root: str | os.PathLike, progress: Progress | None = None,
        *, finish: bool = True,
    ) -> AddReport:
        """Index images whose features (by entry key) were extracted with this index's method and
        settings: cached, or Ray's batches. Several calls pass ``finish=False``, then ``finish``."""
        self._writable()
        return self._ingest.add_entries(entries, Path(os.path.abspath(root)), progress, features, finish)

    def finish(self, progress: Progress | None = None) -> None:
        """End an update made of several ``add_features(finish=False)`` calls (``Ingest.finish``)."""
        self._writable()
        self._ingest.finish(progress)

    def pending(self, entries: list[ImageEntry], root: str | os.PathLike) -> list[ImageEntry]:
        """The entries ``add`` would extract (not indexed under ``root`` as they are), for Ray's workers."""
        return self._ingest.pending(entries, Path(os.path.abspath(root)), refresh_stats=not self.read_only)

    def record_skipped(self, skipped: dict[str, str], root: str | os.PathLike) -> None:
        """Record images (key -> reason) whose extraction failed elsewhere (``distributed``)."""
        self._writable()
        self._ingest.record_skipped(skipped, Path(os.path.abspath(root)))

    def remove(self, paths: Iterable[str | os.PathLike], keep_out: bool = True) -> list[str]:
        """Forget images, given as file paths or keys. ``keep_out`` records the removal: indexing
        their folder leaves them out until ``restore`` or an ``add`` by name brings them back."""
        self._writable()
        return removal.remove(self._store, self._ingest, paths, keep_out)

    def forget(self, rows: list[ImageRow]) -> list[str]:
        """Forget images by their rows, unrecorded, the vectors left to the next update (repairs)."""
        self._writable()
        return self._ingest.forget(rows, save=False)

    def restore(self, paths: Iterable[str | os.PathLike], progress: Progress | None = None) -> AddReport:
        """Undo ``remove`` for files given as paths or keys: index them again (gone ones are skipped)."""
        self._writable()
        return removal.restore(self._store, self._ingest, paths, progress)

    def removed(self) -> list[RemovedImage]:
        """The files removed on purpose, by root and key."""
        return [RemovedImage(r["path"], row_file(r), r["at"]) for r in self._store.exclusions()]

    # querying (``search``) -----------------------------------------------------------------
    def query(
        self, image: str | os.PathLike | np.ndarray | Features, config: QueryConfig | None = None, *,
        mask: str | os.PathLike | np.ndarray | None = None, exclude: Collection[int] = (),
        itself: str | os.PathLike | bytes | None = None, **settings: object,
    ) -> QueryResult:
        """The one query entry point of every interface: ``image`` (a file, RGB pixels, or features
        extracted already, which get no second pass) searched as ``config`` asks (``settings``: its
        fields overridden, ``k=5``). A query file's ``<stem>.mask.png`` is its mask unless ``mask``
        is given; ``exclude``: ids left out; ``itself``: the query's file or bytes when ``image`` is
        not a file, whose copies ``exclude_self`` leaves out. The hits, best first, with the
        query-side features each was verified with."""
        config = replace(config or QueryConfig(), **settings).validate()
        top_k = self.config.top_k if config.keypoints is None else config.keypoints
        if config.exclude_self:
            exclude = set(exclude) | removal.identical_to_query(self._store, image, itself)
        self._search.check_ready(self.directory, writing=self._lock is not None)
        start, name = time.perf_counter(), (f"{image}: " if isinstance(image, (str, os.PathLike)) else "")
        if isinstance(image, Features):
            features, refine_from = image, None
        else:
            pixels, mask = query_input(image, mask)
            features, refine_from = self.extract(pixels, mask, top_k), (pixels if config.refine else None)
        request = QueryRequest(config.k, config.rerank, config.expand, frozenset(exclude), top_k, config.trace,
                               config.regions and mask is None, config.kept)  # regions: a whole photo (given features: unless masked)
        extracted = time.perf_counter()
        result = self._search.run(features, request, name, refine_from, mask)
        if config.confident_only:
            result = replace(result, hits=[h for h in result.hits if h.confident])
        return replace(result, extract_seconds=extracted - start, search_seconds=time.perf_counter() - extracted)

    def identical(self, image: str | os.PathLike | bytes) -> set[int]:
        """The ids of the indexed images that are ``image`` itself (``removal.identical_ids``)."""
        return removal.identical_ids(self._store, image)

    def stored(self, image_id: int) -> tuple[Path, Features]:
        """An indexed image's file and the features stored for it."""
        row = self.image(image_id)
        if row is None:
            raise RetrievalError(f"{self.directory}: no image with id {image_id}")
        return Path(row["root"], row["path"]), self._features.of_row(row)

    def image(self, image_id: int) -> ImageRow | None:  # None: no such image
        return self._store.images_by_id([image_id]).get(image_id)

    def image_at(self, root: str | os.PathLike, key: str) -> ImageRow | None:  # the row of ``key`` under ``root``
        return self._store.image(str(root), key)

    def page(self, after: int, limit: int, label: str | None = None, containing: str | None = None) -> tuple[list[ImageRow], int]:
        """Rows by id after ``after`` and how many match in all (``Store.page_images``)."""
        return self._store.page_images(after, limit, label, containing)

    def roots(self, most: int) -> list[str]:  # up to ``most`` of the folders images are indexed under
        return self._store.roots(most)

    def generation(self) -> int:  # increased by every committed change
        return self._store.generation()

    def built_with(self) -> str:  # the identity of the feature method the index was built with
        return built_with(self._store)

    def links(self) -> Iterator[tuple[int, int, int]]:
        """Every verified link between two views once, as (image id, other id, verified matches)."""
        return self._store.all_links()

    def snapshot(self, destination: str | os.PathLike) -> Snapshot:
        """The index copied to the new ``destination`` as of one change, others writing or not (``index.snapshot``)."""
        return take_snapshot(self.directory, Path(destination))

    def check(self, repair: bool = False) -> list[Finding]:
        """Verify the index, and with ``repair`` (opened for writing) rebuild what is derived (``check``)."""
        return check_index(self, self.parts(), repair)

    def parts(self) -> IndexParts:
        """The index's parts, for code that keeps their invariants itself: ``check``'s repairs
        and the scale benchmark's bulk loading (the layout test allows no other caller)."""
        return IndexParts(self._store, self._features, self._first_stage, self._linker)

    def summary(self) -> dict:
        """What is in the index, for ``dalf-retrieve info`` (``describe.summary``)."""
        return describe.summary(self.directory, self._store, self.quantiser, self._features.stored_bytes())

    def images(self) -> Iterator[IndexedImage]:
        """Every indexed image, by id, read page by page (memory does not grow with the index)."""
        for r in self._store.iter_images():
            yield IndexedImage(r["id"], r["path"], row_file(r), r["label"], r["n_keypoints"], r["width"], r["height"], r["indexed_at"])

    def close(self) -> None:
        self._store.close()
        self._features.close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def __enter__(self) -> RetrievalEngine:
        return self

    def __exit__(self, *exc: object) -> None:  # closed, writer lock freed, even after an error
        self.close()

    def _writable(self) -> None:
        if self.read_only:
            raise RetrievalError(f"{self.directory}: opened read-only")
