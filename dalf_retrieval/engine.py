"""``RetrievalEngine``: build, update and query a Bag-of-Visual-Words index of local
features (DALF by default, or any method of ``methods``).

An index directory holds ``index.sqlite`` (metadata, histograms, the change log,
description), ``vocabulary-<hash>.npy`` (words x descriptor-size centroids),
``vectors-<seq>.faiss``/``.npz`` (the vector checkpoint, ``vectors``), ``features.sqlite``
(per-image keypoints and descriptors; ``features/`` in formats 1 and 2) and ``index.lock``
(held by the one process allowed to write). SQLite is the source of truth: images are
committed in small batches (``_Batch``), with their changes logged, so a crash loses at most
the batch in flight; the vectors, derived data, are a checkpoint that opening catches up with
the log."""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import sqlite3
import time
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import cv2
import numpy as np

from dalf_model import DALFExtractor, Features, ImageError, MaskError
from dalf_model.extractor import resolve_precision
from dalf_model.image_io import load_image
from dalf_model.weights import file_sha256

from . import __version__
from .atomic import save_npy
from . import vectors as first_stage
from .bovw import ENCODINGS, encode
from .directory import CREATING_FILE, DB_FILE, index_exists, index_state, refuse_unusable, writer_active, writer_lock
from .errors import IncompatibleIndexError, IndexNotFoundError, NoFeaturesError, RetrievalError, VocabularyError
from .features_store import FeatureStore
from .rerank import DEFAULT_SHORTLIST, Evidence, Scored, match_evidence
from .rerank import expansion
from .rerank import links as view_links
from .rerank.links import DEFAULT_LINK_CANDIDATES
from .rerank import region as object_region
from .rerank import rerank as shortlist_rerank
from .methods import DEFAULT_BORDER_MARGIN, DEFAULT_MAX_SIDE, ENGINE_METHODS, DALFMethod, FeatureMethod, bounded_features, make_method
from .scan import ImageEntry, check_patterns, entry_for, mask_for, matches_pattern, row_file, row_label, scan_images
from .store import FORMAT_VERSION, READABLE_FORMATS, Store, decode_words, encode_words, now
from .vector_index import SEARCH_KINDS
from .vocabulary import SAMPLES_PER_WORD, VOCABULARY_GROWTH, Quantiser, sample_evenly, train_vocabulary

logger = logging.getLogger(__name__)

Progress = Callable[[int, int, str], None]
MethodSource = FeatureMethod | DALFExtractor | None
COMMIT_IMAGES, COMMIT_SECONDS = 100, 0.25  # a batch of images committed together (``_Batch``)


@dataclass(frozen=True)
class IndexConfig:
    """How an index is built; stored in ``index_info`` and checked when it is opened."""

    method: str = "dalf"  # feature method: "dalf", "sift", "orb" or "akaze" (see ``methods``)
    vocab_size: int = 2000  # visual words (fewer while the collection is small; see vocabulary_size)
    sample: int = 100_000  # descriptors sampled evenly over the images to train them
    encoding: str = "sqrt-tfidf"  # "sqrt-tfidf" (measured best with 2000 words), "tfidf" or "paper"
    top_k: int = 1024  # keypoints per image
    seed: int = 0  # K-Means and sampling seed
    search: str = "auto"  # "exact", "compressed" (IVF-PQ, for millions) or "auto" (compressed from 50,000 images)
    precision: str = "auto"  # DALF: "float32", "bfloat16" (fast) or "auto" (whichever measured faster)
    mask_margin: int = 0  # keep keypoints this many pixels inside their mask (0: the paper's protocol)
    max_side: int = DEFAULT_MAX_SIDE  # extract from images downscaled to this longer side (0: full size)
    border_margin: int = DEFAULT_BORDER_MARGIN  # drop keypoints this many pixels from the image border (0: keep them)
    links: int = DEFAULT_LINK_CANDIDATES  # candidates verified per new image to link it to its views (0: no links)


@dataclass
class AddReport:
    """What one ``add`` / ``index_folder`` call did."""

    added: list[str]
    unchanged: list[str]
    skipped: dict[str, str]  # key -> reason
    removed: list[str]
    excluded: list[str] = field(default_factory=list)  # left out: removed earlier (``remove``), or matching a pattern


@dataclass(frozen=True)
class FolderScan:
    """What an update of a folder looks at (``RetrievalEngine.scan_folder``)."""

    root: Path  # absolute
    entries: list[ImageEntry]  # the images to index
    present: set[str]  # the keys of every image there, left out or not: pruning keeps their rows
    excluded: list[str]  # the keys left out


@dataclass(frozen=True)
class IndexedImage:
    """One indexed image, as ``dalf-retrieve list`` shows it."""

    id: int
    path: str  # the key: relative to its collection root
    absolute_path: str
    label: str
    keypoints: int
    width: int
    height: int
    indexed_at: str | None  # ISO 8601, UTC


@dataclass(frozen=True)
class RemovedImage:
    """A file removed on purpose, which indexing its folder leaves out."""

    path: str
    absolute_path: str
    removed_at: str


@dataclass(frozen=True)
class Hit:
    """One query result."""

    id: int
    path: str
    label: str
    score: float  # first-stage cosine; when re-ranked, plus the verified matches
    rank: int = 0
    verified: int | None = None  # verified local matches with the query (None: not re-ranked)
    absolute_path: str = ""  # the indexed file: its collection root joined with ``path``
    significance: float | None = None  # -log10 of the verified count's chance level (``rerank.confidence``)
    confident: bool | None = None  # beyond what unrelated images reach (None: not re-ranked)


@dataclass(frozen=True)
class _Ranking:
    """A query's ranking before it becomes hits: (id, score) best first, what re-ranking
    found per candidate, and the rows read."""

    found: list[tuple[int, float]]
    evidence: dict[int, Evidence]
    rows: dict[int, dict]


@dataclass(frozen=True)
class _Prepared:
    """An image read and extracted, waiting in a ``_Batch`` to be committed."""

    entry: ImageEntry
    sha: str
    stat: os.stat_result
    features: Features
    existing: dict | None  # the row of the file's previous content, replaced on commit


@dataclass
class _Batch:
    """Images committed together, one fsync for all: at most ``COMMIT_IMAGES`` of them, or
    as many as ``COMMIT_SECONDS`` of reading and extraction gave (a few DALF images: batches
    pay off where features are given and an image costs milliseconds), so that a crash or
    Ctrl-C loses little work (it is redone by the next run) and never a committed image."""

    images: list[_Prepared] = field(default_factory=list)
    started: float = 0.0

    def add(self, prepared: _Prepared) -> None:
        if not self.images:
            self.started = time.monotonic()
        self.images.append(prepared)

    def key_of(self, sha: str) -> str | None:
        """The key of the image in the batch with this content, if any."""
        return next((p.entry.key for p in self.images if p.sha == sha), None)

    def full(self) -> bool:
        return len(self.images) >= COMMIT_IMAGES or (bool(self.images) and time.monotonic() - self.started >= COMMIT_SECONDS)

    def take(self) -> list[_Prepared]:
        images, self.images = self.images, []
        return images


def _disk_full(err: BaseException) -> bool:
    """Whether a write failed for want of space (the OS's error, or SQLite's)."""
    if isinstance(err, sqlite3.OperationalError):
        return "full" in str(err)
    return isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)


# what reading or extracting one image may raise: the image is skipped with ``skip_reason``
EXTRACTION_ERRORS = (ImageError, MaskError, MemoryError, RuntimeError, cv2.error)


def skip_reason(err: BaseException, path: str | os.PathLike) -> str:
    """Why the image at ``path`` is skipped after reading or extracting it raised ``err``
    (one of ``EXTRACTION_ERRORS``): the same words wherever the extraction ran."""
    if isinstance(err, (ImageError, MaskError)):
        return str(err).removeprefix(f"{path}: ")
    detail = str(err).strip().splitlines()[0] if str(err).strip() else "no details"  # out of memory, a torch or OpenCV failure
    return f"extraction failed ({type(err).__name__}: {detail[:200]})"


# index_info values are text; these are numbers (the configuration's, by its fields' types)
NUMERIC_INFO = {"format_version", "last_image_id", "vectors_checkpoint"} | {
    f.name for f in fields(IndexConfig) if isinstance(f.default, int)
}


def _same_stat(row: dict, stat: os.stat_result) -> bool:
    """Whether a file still has the size and modification time recorded when it was indexed
    (rows of older indexes recorded neither: their files are hashed)."""
    return row.get("file_size") == stat.st_size and row.get("file_mtime_ns") == stat.st_mtime_ns


def _release(store: Store | None, lock) -> None:
    """Close what an opening or creation that failed had taken."""
    if store is not None:
        store.close()
    if lock is not None:
        lock.close()


def validate(config: IndexConfig) -> None:
    """Reject configurations that cannot work, with the option to change."""
    if config.method not in ENGINE_METHODS:
        raise RetrievalError(f"unknown method {config.method!r}; choose one of {', '.join(ENGINE_METHODS)}")
    if config.encoding not in ENCODINGS:
        raise RetrievalError(f"unknown encoding {config.encoding!r}; choose one of {', '.join(ENCODINGS)}")
    if config.vocab_size < 2:
        raise RetrievalError(f"the vocabulary needs at least 2 words, got vocab_size={config.vocab_size}")
    if config.sample < SAMPLES_PER_WORD * config.vocab_size:
        raise RetrievalError(
            f"{config.vocab_size} words need at least {SAMPLES_PER_WORD * config.vocab_size} sampled descriptors"
            f" ({SAMPLES_PER_WORD} per word), got sample={config.sample}"
        )
    if config.max_side and config.max_side < 64:
        raise RetrievalError(f"max_side must be 0 (no limit) or at least 64 pixels, got {config.max_side}")
    if config.search not in SEARCH_KINDS:
        raise RetrievalError(f"unknown search {config.search!r}; choose one of {', '.join(SEARCH_KINDS)}")
    resolve_precision(config.precision)  # raises on an unknown name
    if config.mask_margin < 0:
        raise RetrievalError(f"mask_margin must be >= 0, got {config.mask_margin}")
    if config.border_margin < 0:
        raise RetrievalError(f"border_margin must be >= 0, got {config.border_margin}")
    if config.links < 0:
        raise RetrievalError(f"links must be >= 0, got {config.links}")
    if config.top_k < 1:
        raise RetrievalError(f"top_k must be positive, got {config.top_k}")


def as_method(method: FeatureMethod | DALFExtractor, config: IndexConfig) -> FeatureMethod:
    """A feature method for ``config`` (a DALF extractor is wrapped as its DALF method)."""
    if isinstance(method, DALFExtractor):
        method = DALFMethod(method, top_k=config.top_k)
    if method.top_k != config.top_k:
        raise RetrievalError(f"the {method.name} method keeps {method.top_k} keypoints, the index {config.top_k}")
    return method


class RetrievalEngine:
    """An index directory and the operations on it."""

    def __init__(
        self, directory: Path, store: Store, config: IndexConfig, read_only: bool, lock=None,
        weights: str | os.PathLike | None = None,
    ):
        self.directory = directory
        self.store = store
        self.config = config
        self.read_only = read_only
        self.weights = weights  # the DALF checkpoint the method is loaded from (None: resolved as load_dalf does)
        self._method: FeatureMethod | None = None
        self.features = FeatureStore(directory, read_only)
        self._lock = lock if read_only or lock is not None else writer_lock(directory)
        self._quantiser: Quantiser | None = None
        self._vectors: first_stage.Vectors | None = None
        self._generation = -1  # of the database when the vectors were last caught up

    # opening ---------------------------------------------------------------------------
    @classmethod
    def create(
        cls, directory: str | os.PathLike, config: IndexConfig = IndexConfig(), feature_method: MethodSource = None,
        weights: str | os.PathLike | None = None,
    ) -> RetrievalEngine:
        """Create a new, empty index in ``directory``; ``feature_method`` (a loaded feature
        method or DALF extractor) saves loading the one ``config`` names, from the DALF
        checkpoint ``weights`` (default: resolved as ``load_dalf`` does)."""
        directory = Path(directory)
        validate(config)
        refuse_unusable(directory, index_state(directory))
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RetrievalError(f"{directory}: cannot create the index directory ({err.strerror})") from None
        lock, store = writer_lock(directory), None  # the lock before anything is created or removed
        try:
            state = index_state(directory)  # again: another process may have created it meanwhile
            if state == "ready":
                raise RetrievalError(f"{directory}: an index exists here already; open it instead")
            refuse_unusable(directory, state)
            if feature_method is None:
                precision = resolve_precision(config.precision) if config.method == "dalf" else "float32"
                feature_method = make_method(config.method, config.top_k, precision, weights)
            method = as_method(feature_method, config)
            config = replace(config, precision=method.precision)
            (directory / CREATING_FILE).touch()
            for leftover in (DB_FILE, DB_FILE + "-wal", DB_FILE + "-shm"):  # of a creation cut short
                (directory / leftover).unlink(missing_ok=True)
            store = Store(directory / DB_FILE)
            store.set_info(
                format_version=FORMAT_VERSION,
                package_version=__version__,
                created_at=now(),
                method_identity=method.identity,
                **({"weights_sha256": method.identity} if config.method == "dalf" else {}),
                generation=0,
                vectors_generation=-1,
                **asdict(config),
            )
            (directory / CREATING_FILE).unlink()
        except BaseException:
            _release(store, lock)
            raise
        engine = cls(directory, store, config, read_only=False, lock=lock, weights=weights)
        engine._method = method
        return engine

    @classmethod
    def open_or_create(
        cls, directory: str | os.PathLike, feature_method: MethodSource = None, weights: str | os.PathLike | None = None,
        **options: object,
    ) -> RetrievalEngine:
        """Open the index in ``directory`` for writing, or create it. ``options`` are
        ``IndexConfig`` fields; for an existing index they must agree with its own."""
        directory = Path(directory)
        if not index_exists(directory):
            return cls.create(directory, IndexConfig(**options), feature_method, weights)
        engine = cls.open(directory, feature_method, read_only=False, weights=weights)
        if "precision" in options and engine.config.method == "dalf":
            options["precision"] = resolve_precision(str(options["precision"]))
        clashes = {k: v for k, v in options.items() if getattr(engine.config, k) != v}
        if clashes:
            stored = ", ".join(f"{k}={getattr(engine.config, k)}" for k in clashes)
            engine.close()
            raise IncompatibleIndexError(
                f"{directory}: this index was built with {stored}; use a new --index-dir for other settings"
            )
        return engine

    @classmethod
    def open(
        cls, directory: str | os.PathLike, feature_method: MethodSource = None, read_only: bool = True,
        weights: str | os.PathLike | None = None,
    ) -> RetrievalEngine:
        """Open an existing index; ``read_only`` (the default) never writes to it. A given
        ``feature_method`` must be the one the index was built with; else it is loaded on
        first use, a DALF one from the checkpoint ``weights`` (default: as ``load_dalf``)."""
        directory = Path(directory)
        state = index_state(directory)
        if state == "absent":
            raise IndexNotFoundError(f"{directory}: no index here; build one with 'dalf-retrieve index DB_DIR'")
        if state == "creating" and writer_active(directory):
            raise IndexNotFoundError(f"{directory}: the index is being built by another process; try again when it has its first images")
        if state == "creating":
            raise IndexNotFoundError(f"{directory}: the index's creation was cut short; run 'dalf-retrieve index DB_DIR' to create it")
        refuse_unusable(directory, state)
        lock, store = None if read_only else writer_lock(directory), None  # a writer's first check: may it write?
        try:
            store = Store(directory / DB_FILE, read_only=read_only)
            info = store.info()
            version = int(info.get("format_version", -1))
            if version not in READABLE_FORMATS:
                raise IncompatibleIndexError(
                    f"{directory}: index format {version}, this version reads formats {', '.join(map(str, READABLE_FORMATS))}"
                )
        except BaseException:
            _release(store, lock)
            raise
        # settings an older index did not record: it was DALF, at full size, border keypoints kept, no links
        defaults = replace(IndexConfig(), max_side=0, border_margin=0, links=0)
        config = IndexConfig(**{
            f.name: type(getattr(defaults, f.name))(info.get(f.name, getattr(defaults, f.name))) for f in fields(IndexConfig)
        })
        if config.search == "hnsw":  # the former approximate kind; the compressed index replaces it
            config = replace(config, search="compressed")
        engine = cls(directory, store, config, read_only, lock=lock, weights=weights)
        if not read_only and version < FORMAT_VERSION:  # older rows still read; new ones are written in this format
            store.set_info(format_version=FORMAT_VERSION)
        if feature_method is not None:
            try:
                engine._use_method(as_method(feature_method, config))
            except RetrievalError:  # another method or model, or another top_k
                engine.close()  # frees the writer lock
                raise
        return engine

    @property
    def method(self) -> FeatureMethod:
        """The feature method, loaded on first use and checked against the index's."""
        if self._method is None:
            self._use_method(make_method(self.config.method, self.config.top_k, self.config.precision, self.weights))
        return self._method

    def _use_method(self, method: FeatureMethod) -> None:
        """Adopt ``method`` if it is the one the index was built with, with the same model."""
        if method.engine_name != self.config.method:
            raise IncompatibleIndexError(
                f"{self.directory}: built with {self.config.method} features, not {method.engine_name}; "
                f"query it with {self.config.method} or build another index"
            )
        info = self.store.info()
        built_with = str(info.get("method_identity") or info["weights_sha256"])
        if method.identity != built_with:
            what = "model weights" if self.config.method == "dalf" else f"{self.config.method} from"
            raise IncompatibleIndexError(
                f"{self.directory}: built with {what} {built_with[:12]}..., not {method.identity[:12]}...; "
                "rebuild the index or use those"
            )
        self._method = method

    # vocabulary --------------------------------------------------------------------------
    @property
    def quantiser(self) -> Quantiser | None:
        """The vocabulary the stored histograms were made with (None before the first)."""
        if self._quantiser is None:
            name = self.store.info().get("vocabulary_file")
            if name:
                try:
                    centroids = np.load(self.directory / name)
                except (OSError, ValueError) as err:
                    problem = "is missing" if isinstance(err, FileNotFoundError) else f"is unreadable ({type(err).__name__})"
                    raise VocabularyError(
                        f"{self.directory}: the vocabulary file {name} {problem}; 'dalf-retrieve check --repair' retrains it"
                    ) from None
                self._quantiser = Quantiser(centroids)
        return self._quantiser

    def vocabulary_size(self, rows: list[dict] | None = None) -> int:
        """Words the stored features support: ``vocab_size``, but no more than one word per
        ``SAMPLES_PER_WORD`` descriptors available for training (at least 2), so a small
        collection gets a small vocabulary that grows with it."""
        keypoints = self.store.totals()[1] if rows is None else sum(r["n_keypoints"] for r in rows)
        available = min(self.config.sample, keypoints)
        return min(self.config.vocab_size, max(2, available // SAMPLES_PER_WORD))

    def _vocabulary_outgrown(self) -> bool:
        """No vocabulary yet, or the collection now supports one ``VOCABULARY_GROWTH`` times
        larger or of the full ``vocab_size``."""
        if self.quantiser is not None and self.quantiser.size >= self.config.vocab_size:
            return False  # full size: no work per update once a collection is large
        if self.store.totals()[0] == 0:
            return False
        if self.quantiser is None:
            return True
        supported, size = self.vocabulary_size(), self.quantiser.size
        return supported > size and (supported >= VOCABULARY_GROWTH * size or supported == self.config.vocab_size)

    def rebuild_vocabulary(self, progress: Progress | None = None) -> None:
        """Train the vocabulary from the stored features and re-histogram every image."""
        self._writable()
        rows = self.store.images()
        # two streaming passes over the stored features: all of them may not fit in memory
        stored = (self.features.descriptors(r["sha256"]) for r in rows)
        with_keypoints = sum(1 for r in rows if r["n_keypoints"])
        samples = sample_evenly(stored, self.config.sample, self.config.seed, non_empty=with_keypoints)
        centroids = train_vocabulary(samples, self.vocabulary_size(rows), self.config.seed)
        # a new file per vocabulary; the database switches to it in the same transaction as
        # the histograms, so a crash never pairs histograms with the wrong vocabulary
        name = f"vocabulary-{hashlib.sha256(centroids.tobytes()).hexdigest()[:12]}.npy"
        save_npy(self.directory / name, centroids)
        quantiser = Quantiser(centroids)
        words = {}
        for done, row in enumerate(rows, 1):
            words[row["id"]] = quantiser.counts(self.features.descriptors(row["sha256"]))
            if progress:
                progress(done, len(rows), row["path"])
        previous = self.store.info().get("vocabulary_file")
        self.store.set_words(words, vocabulary_file=name)
        self._quantiser = quantiser
        if previous and previous != name:
            (self.directory / previous).unlink(missing_ok=True)
        self.rebuild_vectors()

    # adding and removing ---------------------------------------------------------------
    def add(self, paths: Iterable[str | os.PathLike], root: str | os.PathLike | None = None, progress: Progress | None = None) -> AddReport:
        """Index image files (masks ``<stem>.mask.png`` beside them are used); unchanged
        files are skipped, changed ones re-indexed. Keys are relative to ``root`` (default:
        the common folder of the files)."""
        files = [Path(os.path.abspath(p)) for p in paths]
        if not files:
            return AddReport([], [], {}, [])
        base = Path(os.path.abspath(root)) if root is not None else Path(os.path.commonpath([f.parent for f in files]))
        return self._add_entries([entry_for(f, base) for f in files], base, progress)

    def index_folder(
        self, folder: str | os.PathLike, prune: bool = True, progress: Progress | None = None,
        exclude: Sequence[str] = (), include_removed: bool = False,
    ) -> AddReport:
        """Index every image under ``folder`` that ``scan_folder`` does not leave out; with
        ``prune``, forget files that disappeared."""
        self._writable()
        scan = self.scan_folder(folder, exclude, include_removed)
        removed = self.prune(scan, save=False) if prune else []
        report = self._add_entries(scan.entries, scan.root, progress)
        report.removed, report.excluded = removed, scan.excluded
        return report

    def scan_folder(self, folder: str | os.PathLike, exclude: Sequence[str] = (), include_removed: bool = False) -> FolderScan:
        """The images under ``folder`` an update indexes: all but those matching one of the
        ``exclude`` globs (``scan.matches_pattern``) and, unless ``include_removed``, those
        removed on purpose (``remove``). Left out is not removed: an indexed file a pattern
        matches stays indexed."""
        check_patterns(exclude)
        root = Path(os.path.abspath(folder))
        if not root.is_dir():
            raise RetrievalError(f"{folder}: not a directory")
        everything = scan_images(root)
        removed = set() if include_removed else {r["path"] for r in self.store.exclusions(str(root))}
        left_out = {e.key for e in everything if e.key in removed or matches_pattern(e.key, exclude)}
        return FolderScan(root, [e for e in everything if e.key not in left_out], {e.key for e in everything}, sorted(left_out))

    def prune(self, scan: FolderScan, save: bool = True) -> list[str]:
        """Forget the rows of files under the scanned root that are no longer there, and the
        recorded removals of such files; their keys. ``save=False`` leaves the vectors to
        the end of the update, as indexing a folder does."""
        root = str(scan.root)
        self.store.forget_exclusions([(root, r["path"]) for r in self.store.exclusions(root) if r["path"] not in scan.present])
        return self._remove_rows([r for r in self.store.images(root) if r["path"] not in scan.present], save=save)

    def remove(self, paths: Iterable[str | os.PathLike], keep_out: bool = True) -> list[str]:
        """Forget images, given as file paths or as their keys relative to their root. With
        ``keep_out`` (the default) the removal is recorded, so that indexing their folder
        leaves them out until ``restore`` or an ``add`` by name brings them back."""
        self._writable()
        chosen, missing = {}, []
        for p in paths:
            found = self._named(p, self._image_at, self.store.images_with_key)
            if not found:
                missing.append(str(p))
            chosen.update((r["id"], r) for r in found)
        if missing:
            earlier = [p for p in missing if self._removed_named(p)]
            told = [f"{p} (removed earlier; restore brings it back)" if p in earlier else p for p in missing]
            raise RetrievalError(f"not in the index: {', '.join(told)}")
        return self._remove_rows(list(chosen.values()), keep_out=keep_out)

    def _removed_named(self, path: str | os.PathLike) -> list[dict]:
        """The recorded removals that ``path`` (a file path or a key) names."""
        return self._named(path, lambda root, key: self.store.exclusions(root, key), lambda key: self.store.exclusions(path=key))

    def restore(self, paths: Iterable[str | os.PathLike], progress: Progress | None = None) -> AddReport:
        """Undo ``remove`` for files given as paths or keys: forget their recorded removal
        and index them again (a file that is gone is reported skipped)."""
        self._writable()
        chosen: dict[tuple[str, str], None] = {}
        missing = []
        for p in paths:
            found = self._removed_named(p)
            if not found:
                missing.append(str(p))
            chosen.update(((r["root"], r["path"]), None) for r in found)
        if missing:
            raise RetrievalError(f"not removed from the index: {', '.join(missing)}")
        self.store.forget_exclusions(chosen)
        report = AddReport([], [], {}, [])
        for root in sorted({root for root, _ in chosen}):
            base = Path(root)
            part = self._add_entries([entry_for(base / key, base) for at, key in chosen if at == root], base, progress)
            report.added += part.added
            report.unchanged += part.unchanged
            report.skipped.update(part.skipped)
        return report

    def removed(self) -> list[RemovedImage]:
        """The files removed on purpose, by root and key."""
        return [RemovedImage(r["path"], row_file(r), r["at"]) for r in self.store.exclusions()]

    def _image_at(self, root: str, key: str) -> list[dict]:
        row = self.store.image(root, key)
        return [] if row is None else [row]

    @staticmethod
    def _named(
        name: str | os.PathLike, at: Callable[[str, str], list[dict]], keyed: Callable[[str], list[dict]],
    ) -> list[dict]:
        """The rows ``name`` names: as a file, those ``at`` (root, key) for each folder above
        it as the root (links not followed, as keys are made); else those ``keyed`` by it."""
        absolute = Path(os.path.abspath(name))
        found = [r for root in absolute.parents for r in at(str(root), absolute.relative_to(root).as_posix())]
        return found or keyed(str(name))

    def _remove_rows(self, rows: list[dict], save: bool = True, keep_out: bool = False) -> list[str]:
        """Forget rows (and features no other row shares); ``save`` rewrites the vectors;
        ``keep_out`` records them as removed on purpose (``remove``)."""
        if not rows:
            return []
        self.store.remove_images([r["id"] for r in rows], exclude=[(r["root"], r["path"]) for r in rows] if keep_out else ())
        for r in rows:
            if self.store.image_with_sha(r["sha256"]) is None:
                self.features.remove(r["sha256"])
        if save:
            self._update_vectors()
        return [r["path"] for r in rows]

    def add_features(
        self, entries: list[ImageEntry], features: dict[str, Features], root: str | os.PathLike, progress: Progress | None = None,
        *, finish: bool = True,
    ) -> AddReport:
        """Index images whose features were extracted already, with this index's method and
        settings (``features`` by entry key); the benchmark builds its indexes this way from
        its cached features. Everything else is as ``add``. An update made of several calls
        (``distributed`` commits batch by batch) passes ``finish=False`` to all but the last,
        so that the vocabulary and vectors are brought up to date once, as by one call."""
        missing = [e.key for e in entries if e.key not in features]
        if missing:
            raise RetrievalError(f"no features given for {', '.join(missing[:3])}")
        return self._add_entries(entries, Path(os.path.abspath(root)), progress, features, finish)

    def pending(self, entries: list[ImageEntry], root: str | os.PathLike) -> list[ImageEntry]:
        """The entries ``add`` would extract: all but those indexed under ``root`` with the
        same content. A file that cannot be read is pending, so that its reason is recorded.
        Lets extraction run elsewhere (``distributed``) for only what needs it."""
        indexed = {r["path"]: r for r in self.store.images(str(Path(os.path.abspath(root))))}
        todo = []
        for entry in entries:
            try:
                unchanged = self._unchanged(indexed.get(entry.key), entry.path)[0]
            except OSError:
                unchanged = False
            if not unchanged:
                todo.append(entry)
        return todo

    def _unchanged(self, row: dict | None, path: Path) -> tuple[bool, os.stat_result, str | None]:
        """Whether the file at ``path`` still holds what ``row`` indexed (None: nothing yet):
        the same size and modification time, so that re-indexing a large folder reads no
        file, or else the same sha256, and then the row's size and time are brought up to
        date for the next run. With the file's stat and its sha256 where it was computed;
        OSError when the file cannot be read."""
        stat = path.stat()
        if row is None or _same_stat(row, stat):
            return row is not None, stat, None
        sha = file_sha256(path)
        if sha != row["sha256"]:
            return False, stat, sha
        if not self.read_only:
            self.store.db["images"].update(row["id"], {"file_size": stat.st_size, "file_mtime_ns": stat.st_mtime_ns})
        return True, stat, sha

    def record_skipped(self, skipped: dict[str, str], root: str | os.PathLike) -> None:
        """Record images (key -> reason) that could not be indexed: ``add``'s own, and
        those whose extraction failed elsewhere (``distributed``)."""
        self._writable()
        base = Path(os.path.abspath(root))
        for key, reason in skipped.items():
            self.store.record_skip(str(base), key, reason)
            logger.warning("%s: skipped: %s", base / key, reason)

    def _add_entries(
        self, entries: list[ImageEntry], root: Path, progress: Progress | None, given: dict[str, Features] | None = None,
        finish: bool = True,
    ) -> AddReport:
        self._writable()
        report = AddReport([], [], {}, [])
        batch = _Batch()
        try:
            for done, entry in enumerate(entries, 1):
                outcome = self._prepare(entry, str(root), batch, None if given is None else given[entry.key])
                if outcome == "unchanged":
                    report.unchanged.append(entry.key)
                elif outcome is not None:
                    report.skipped[entry.key] = outcome
                    self.record_skipped({entry.key: outcome}, root)
                if batch.full():
                    report.added += self._commit(batch, str(root))
                if progress:
                    progress(done, len(entries), entry.key)
            report.added += self._commit(batch, str(root))
            if finish and self._vocabulary_outgrown():
                self.rebuild_vocabulary()
            elif finish:  # new images, or an earlier run was cut short
                self._update_vectors()
            if finish:
                self.link_pending(progress)
        except (OSError, sqlite3.OperationalError) as err:
            if not _disk_full(err):
                raise
            raise RetrievalError(
                f"{self.directory}: the disk is full; the {len(report.added)} images indexed before are kept, "
                "and the next run goes on from there once there is room"
            ) from None
        return report

    def _prepare(self, entry: ImageEntry, root: str, batch: _Batch, features: Features | None = None) -> str | None:
        """Read one file and extract its features (unless given) into ``batch``; returns
        None when it joined the batch, else "unchanged" or the reason it is skipped."""
        existing = self.store.image(root, entry.key)
        try:
            unchanged, stat, sha = self._unchanged(existing, entry.path)
            if unchanged:
                return "unchanged"
            sha = sha or file_sha256(entry.path)
        except OSError as err:
            return f"cannot read file ({err.strerror})"
        twin = self.store.image_with_sha(sha)
        if twin is not None and (existing is None or twin["id"] != existing["id"]):
            return f"duplicate of {twin['path']}"
        if batch.key_of(sha) is not None:
            return f"duplicate of {batch.key_of(sha)}"
        try:
            if features is None:
                features = self._extract(load_image(entry.path), entry.mask)
        except EXTRACTION_ERRORS as err:
            return skip_reason(err, entry.path)
        batch.add(_Prepared(entry, sha, stat, features, existing))
        return None

    def _commit(self, batch: _Batch, root: str) -> list[str]:
        """Index the images of ``batch`` and empty it: their features in one transaction,
        then their rows in one (a crash between leaves unused features, which ``check``
        finds); returns their keys. A changed file's old row goes first."""
        if not batch.images:
            return []
        images, quantiser = batch.take(), self.quantiser
        self._remove_rows([p.existing for p in images if p.existing is not None], save=False)  # vectors are saved at the end
        stored = self.features.save_many([(p.sha, p.features) for p in images])
        self.store.add_images([
            {
                "path": p.entry.key,
                "root": root,
                "label": p.entry.label,
                "width": features.image_size[1],
                "height": features.image_size[0],
                "n_keypoints": len(features),
                "sha256": p.sha,
                "mask_path": p.entry.mask.relative_to(root).as_posix() if p.entry.mask else None,
                "indexed_at": now(),
                "words": None if quantiser is None else encode_words(quantiser.counts(features.descriptors)),
                "file_size": p.stat.st_size,
                "file_mtime_ns": p.stat.st_mtime_ns,
            }
            for p, features in zip(images, stored)
        ])
        return [p.entry.key for p in images]

    def _extract(self, pixels: np.ndarray, mask: str | os.PathLike | np.ndarray | None, top_k: int | None = None) -> Features:
        """The index's features: inside the mask shrunk by ``mask_margin``, none within
        ``border_margin`` of the border, at most ``max_side``; ``top_k`` keypoints (default:
        the index's)."""
        config = self.config
        method = self.method if top_k is None else self.method.with_top_k(top_k)
        return bounded_features(method, pixels, mask, config.mask_margin, config.max_side, config.border_margin)

    def query_keypoints(self, keypoints: int | None = None) -> int:
        """Keypoints extracted from a query: ``keypoints``, else the index's ``top_k`` (twice
        as many measured no better on whole photos, and made chance matches confident: README)."""
        count = self.config.top_k if keypoints is None else keypoints
        if count < 1:
            raise RetrievalError(f"a query needs at least one keypoint, got {count}")
        return count

    # vectors -------------------------------------------------------------------------------
    def _refresh(self) -> None:
        """Pick up what another process wrote since this one last looked: the changes alone
        (``vectors.catch_up``), or everything when the vocabulary changed."""
        generation = self.store.generation()
        if self._vectors is None or generation == self._generation:
            return
        if self.store.info().get("vocabulary_file") != self._vectors.vocabulary:
            self._vectors, self._quantiser = None, None
        elif not first_stage.catch_up(self._vectors, self.store, self.quantiser.size, self.config.encoding):
            self._vectors = None
        self._generation = generation

    def _encoded(self) -> first_stage.Vectors:
        """The vectors in force: the checkpoint caught up with the database, or, where there
        is none (an older index, a new vocabulary), built in memory."""
        if self._vectors is None:
            generation = self.store.generation()
            vocabulary, words = self.store.info().get("vocabulary_file", ""), self.quantiser.size
            try:
                vectors = first_stage.load(self.directory, self.store, words, self.config.encoding, vocabulary, self.read_only)
            except (OSError, ValueError, KeyError, RuntimeError) as err:  # FAISS reports a damaged file as RuntimeError
                logger.warning("%s: the vector checkpoint is unreadable (%s); searching without it; "
                               "'dalf-retrieve check --repair' rewrites it", self.directory, type(err).__name__)
                vectors = None
            if vectors is None:  # bounded memory at any size: a large collection's is compressed
                vectors = first_stage.build(self.store, words, self.config.encoding, self.config.search, vocabulary)
                if self.read_only:
                    vectors.index.keep_appends_apart()
            self._vectors, self._generation = vectors, generation
        return self._vectors

    def _update_vectors(self) -> None:
        """Bring the vectors up to date after a change, at a cost proportional to the change;
        rebuild or write a checkpoint when the policy of ``vectors`` says so."""
        if self.quantiser is None:
            return
        self._refresh()
        vectors = self._encoded()
        images = len(vectors.index)  # caught up: every image with a histogram (counting them in SQL reads every row)
        if vectors.stale(images, self.config.search):
            self.rebuild_vectors(previous=vectors)
        elif vectors.due_checkpoint(images):
            first_stage.save(vectors, self.directory, self.store)

    def rebuild_vectors(self, previous: first_stage.Vectors | None = None) -> None:
        """Re-encode every histogram with a fresh idf and write the checkpoint (``previous``:
        vectors whose compressed index's training may be kept)."""
        self._vectors = None
        vocabulary = self.store.info().get("vocabulary_file", "")
        vectors = first_stage.build(self.store, self.quantiser.size, self.config.encoding, self.config.search, vocabulary, previous)
        first_stage.save(vectors, self.directory, self.store)
        self._vectors, self._generation = vectors, self.store.generation()

    def vectors_current(self) -> bool:
        """Whether a checkpoint for the current vocabulary exists (a log since it is fine)."""
        info = self.store.info()
        return "vectors_checkpoint" in info and info.get("vectors_vocabulary") == info.get("vocabulary_file")

    def _writable(self) -> None:
        if self.read_only:
            raise RetrievalError(f"{self.directory}: opened read-only")

    # links ---------------------------------------------------------------------------------
    def link_pending(self, progress: Progress | None = None) -> int:
        """Make the links (``rerank.links``) of the images that have none yet: each is
        verified against its ``config.links`` best first-stage candidates, and committed
        batch by batch, so a run cut short goes on where it stopped. Returns the images linked."""
        self._writable()
        pending = self.store.unlinked_ids() if self.config.links and self.quantiser is not None else []
        for start in range(0, len(pending), COMMIT_IMAGES):
            found, rows = {}, self.store.images_by_id(pending[start : start + COMMIT_IMAGES])
            for image_id, path in [(i, row["path"]) for i, row in rows.items()]:  # rows gains the candidates' rows
                found[image_id] = self._links_of(image_id, rows)
                if progress:
                    progress(start + len(found), len(pending), f"linking {path}")
            self.store.add_links(found)
        return len(pending)

    def _links_of(self, image_id: int, rows: dict[int, dict]) -> list[view_links.Link]:
        """An indexed image's confident links among its first-stage candidates."""
        try:
            features = self._stored_features(rows[image_id])
        except OSError:  # lost features: no links ('check' reports the image)
            return []
        if len(features) == 0:
            return []
        vector = self._exact_vectors([image_id], rows)
        candidates = [i for i, _ in self._first_stage(vector, self.config.links, rows, frozenset({image_id}))]
        return view_links.confident_links(features, candidates, lambda i: self._features_or_none(rows[i]))

    def _features_or_none(self, row: dict) -> Features:
        """An indexed image's stored features, or none when they are gone (removed by a writer since)."""
        try:
            return self._stored_features(row)
        except OSError:
            return Features.empty((row["height"], row["width"]))

    # querying --------------------------------------------------------------------------------
    def query(
        self, image: str | os.PathLike | np.ndarray, k: int = 20, mask: str | os.PathLike | np.ndarray | None = None,
        rerank: int = DEFAULT_SHORTLIST, expand: bool = False, exclude: Collection[int] = (), refine: bool = True,
        keypoints: int | None = None,
    ) -> list[Hit]:
        """The ``k`` most similar indexed images (fewer if the index holds fewer), leaving
        out the ids in ``exclude`` (e.g. ``identical(image)``: the query's own file).

        Like indexing, a query file's ``<stem>.mask.png`` beside it is its mask unless
        ``mask`` is given. The first ``rerank`` candidates are re-scored by verified local
        matches, and with ``expand`` the query is expanded by its verified results
        (``query_features``). A query without a mask gets a second pass with ``refine``:
        the region its confident best hit's verified matches cover, or without a confident
        best hit the whole photo, extracted enlarged and queried on its own
        (``rerank.region``). ``keypoints``: see ``query_keypoints``.
        """
        self._ready_to_query(k, rerank, expand)
        top_k = self.query_keypoints(keypoints)
        pixels, mask = self._query_input(image, mask)
        features = self._extract(pixels, mask, top_k)
        name = f"{image}: " if isinstance(image, (str, os.PathLike)) else ""
        refine_from = pixels if refine and mask is None else None
        return self._answer(features, k, name, rerank, expand, frozenset(exclude), refine_from, top_k)

    def _refined(
        self, pixels: np.ndarray, features: Features, first: _Ranking, k: int, rerank: int, expand: bool,
        exclude: frozenset[int], top_k: int,
    ) -> _Ranking:
        """The second pass of a whole-photo query (``rerank.region``), merged with the first:
        each image keeps its better score and the evidence with more verified matches. It
        extracts, with ``top_k`` keypoints as the photo had, the region of the confident best
        hit's matches, or with no confident best hit the whole photo enlarged (nothing when
        it cannot be enlarged: it is at ``max_side`` already)."""
        best = first.evidence.get(first.found[0][0]) if first.found else None
        whole = object_region.whole_photo(features.image_size)
        if best is not None and best.confident:
            region = object_region.verified_region(features.keypoints[best.pairs[:, 0]], features.image_size)
        else:
            region = whole
        if region is None:
            return first
        crop, factor = object_region.region_pixels(pixels, region, self.config.max_side)
        if factor == 1.0 and region == whole:
            return first  # the first pass again
        inside = self._extract(crop, None, top_k)
        if len(inside) == 0:
            return first
        second = self._ranked(object_region.to_image(inside, region, factor, features.image_size), k, "", rerank, expand, exclude)
        scores = dict(first.found)
        for image_id, score in second.found:
            scores[image_id] = max(score, scores.get(image_id, score))
        evidence = dict(first.evidence)
        for image_id, seen in second.evidence.items():
            if image_id not in evidence or seen.verified > evidence[image_id].verified:
                evidence[image_id] = seen
        found = sorted(scores.items(), key=lambda f: -f[1])
        return _Ranking(found, evidence, {**first.rows, **second.rows})

    def identical(self, image: str | os.PathLike | bytes) -> set[int]:
        """The ids of the indexed images that are ``image`` itself: the same file (its
        absolute or its resolved path) or a byte-identical copy (the same sha256; given
        ``bytes``, such as an upload, only that). Re-encoded or resized copies are others."""
        if isinstance(image, bytes):
            return self._ids_with_sha(hashlib.sha256(image).hexdigest())
        paths = {Path(os.path.abspath(image)), Path(os.path.realpath(image))}
        ids = {r["id"] for path in paths for r in self._named(path, self._image_at, lambda key: [])}
        try:
            return ids | self._ids_with_sha(file_sha256(Path(image)))
        except OSError:  # unreadable: the query itself reports it
            return ids

    def _ids_with_sha(self, sha256: str) -> set[int]:
        twin = self.store.image_with_sha(sha256)
        return set() if twin is None else {twin["id"]}

    def query_image_features(
        self, image: str | os.PathLike | np.ndarray, mask: str | os.PathLike | np.ndarray | None = None,
        keypoints: int | None = None,
    ) -> Features:
        """The features ``query`` extracts from a query image (the mask beside a query file
        unless ``mask`` is given; ``keypoints`` as ``query_keypoints``)."""
        return self._extract(*self._query_input(image, mask), self.query_keypoints(keypoints))

    @staticmethod
    def _query_input(
        image: str | os.PathLike | np.ndarray, mask: str | os.PathLike | np.ndarray | None,
    ) -> tuple[np.ndarray, str | os.PathLike | np.ndarray | None]:
        """A query's pixels and mask: the one given, else the ``<stem>.mask.png`` beside a query file."""
        if mask is None and isinstance(image, (str, os.PathLike)):
            mask = mask_for(Path(image))
        return load_image(image), mask

    def stored(self, image_id: int) -> tuple[Path, Features]:
        """An indexed image's file and the features stored for it."""
        row = self.store.images_by_id([image_id]).get(image_id)
        if row is None:
            raise RetrievalError(f"{self.directory}: no image with id {image_id}")
        return Path(row["root"], row["path"]), self._stored_features(row)

    def _stored_features(self, row: dict) -> Features:
        return self.features.load(row["sha256"], (row["height"], row["width"]))

    def query_features(
        self, features: Features, k: int = 20, name: str = "", rerank: int = DEFAULT_SHORTLIST, expand: bool = False,
        exclude: Collection[int] = (), refine_from: np.ndarray | None = None, keypoints: int | None = None,
    ) -> list[Hit]:
        """The query path after extraction: ``query`` ends here. The first ``rerank``
        candidates of the first stage are re-scored by verified local matches (0: the first
        stage alone); ``expand`` adds query expansion from verified results
        (``rerank.expansion``); ``refine_from``, the pixels of a whole-photo query, adds its
        second pass (the region of the confident best hit's matches, else the photo
        enlarged: ``rerank.region``), extracted with ``keypoints`` (as ``query_keypoints``).
        ``name`` prefixes the no-features error; the ids in ``exclude`` are left out, ``k``
        hits still returned where the index holds enough others."""
        self._ready_to_query(k, rerank, expand)
        return self._answer(features, k, name, rerank, expand, frozenset(exclude), refine_from, self.query_keypoints(keypoints))

    def _answer(
        self, features: Features, k: int, name: str, rerank: int, expand: bool, exclude: frozenset[int],
        refine_from: np.ndarray | None, top_k: int,
    ) -> list[Hit]:
        """First stage, re-ranking (and expansion), the second pass; the caller has checked
        ``_ready_to_query``."""
        ranking = self._ranked(features, k, name, rerank, expand, exclude)
        if refine_from is not None and rerank:
            ranking = self._refined(refine_from, features, ranking, k, rerank, expand, exclude, top_k)
        return self._hits(ranking, k)

    def _ranked(
        self, features: Features, k: int, name: str, rerank: int, expand: bool = False, exclude: frozenset[int] = frozenset(),
    ) -> _Ranking:
        if len(features) == 0:
            raise NoFeaturesError(f"{name}no {self.config.method.upper()} keypoints found (inside the mask); cannot query")
        vector = encode(self.quantiser.counts(features.descriptors)[None], self.config.encoding, self._encoded().idf)
        rows: dict[int, dict] = {}
        found = self._first_stage(vector, max(k, rerank), rows, exclude)
        evidence: dict[int, Evidence] = {}
        if rerank:
            def load(image_id: int) -> Features:
                return self._features_or_none(rows[image_id])

            head = shortlist_rerank(features, found[:rerank], load)
            evidence = {s.id: s.evidence for s in head}
            anchors = expansion.trusted(head) if expand else []
            if anchors:
                head = self._expanded(features, vector, anchors, head, evidence, rows, rerank, load, exclude)
            if self.config.links:
                head = self._linked(features, vector, head, evidence, rows, load, exclude)
            found = [(s.id, s.score) for s in head] + [f for f in found[rerank:] if f[0] not in evidence]
        return _Ranking(found, evidence, rows)

    def _hits(self, ranking: _Ranking, k: int) -> list[Hit]:
        rows, evidence = ranking.rows, ranking.evidence
        hits = []
        for rank, (i, score) in enumerate(ranking.found[:k], 1):
            seen = evidence.get(i)
            hits.append(Hit(
                i, rows[i]["path"], row_label(rows[i]), score, rank, None if seen is None else seen.verified, row_file(rows[i]),
                None if seen is None else round(seen.significance, 3), None if seen is None else seen.confident,
            ))
        return hits

    def _expanded(
        self, features: Features, vector: np.ndarray, anchors: list[int], head: list[Scored],
        evidence: dict[int, Evidence], rows: dict[int, dict], rerank: int, load: Callable[[int], Features],
        exclude: frozenset[int] = frozenset(),
    ) -> list[Scored]:
        """Query expansion (``rerank.expansion``): search again with the trusted ``anchors``
        added to the query ``vector``, shortlist up to ``rerank`` new candidates, and re-score
        them with the first shortlist ``head``. ``evidence`` and ``rows`` gain the new ones."""
        expanded = expansion.expanded_vector(vector, self._exact_vectors(anchors, rows))
        shortlisted = [s.id for s in head]
        new = [f for f in self._first_stage(expanded, rerank + len(shortlisted), rows, exclude) if f[0] not in evidence][:rerank]
        candidates = dict(zip(shortlisted, (float(s) for s in self._exact_vectors(shortlisted, rows) @ expanded[0])))
        candidates.update(new)
        return expansion.rescore(features, list(candidates.items()), evidence, anchors[0], load)

    def _linked(
        self, features: Features, vector: np.ndarray, head: list[Scored], evidence: dict[int, Evidence],
        rows: dict[int, dict], load: Callable[[int], Features], exclude: frozenset[int] = frozenset(),
    ) -> list[Scored]:
        """``head`` re-scored with the views linked to its confident first hits
        (``rerank.links``): each scores the better of its own verified matches and those it
        shares through an anchor; linked views the shortlist missed are matched with the
        query and join. ``evidence`` and ``rows`` gain them."""
        anchored = view_links.anchors(head)
        if not anchored:
            return head
        through = view_links.through_scores(anchored, self.store.links_of(s.id for s in anchored))
        new = [i for i in through if i not in evidence and i not in exclude]
        rows.update(self.store.images_by_id([i for i in new if i not in rows]))
        new = [i for i in new if i in rows]  # removed meanwhile: left out
        scored = [Scored(s.id, max(s.score, through.get(s.id, 0.0)), s.evidence) for s in head]
        for image_id, cosine in zip(new, self._exact_vectors(new, rows) @ vector[0]):
            evidence[image_id] = match_evidence(features, load(image_id))
            scored.append(Scored(image_id, max(float(evidence[image_id].verified), through[image_id]) + float(cosine), evidence[image_id]))
        return sorted(scored, key=lambda item: -item.score)

    def _first_stage(
        self, vector: np.ndarray, count: int, rows: dict[int, dict], exclude: frozenset[int] = frozenset(),
    ) -> list[tuple[int, float]]:
        """The ``count`` best (id, cosine) for an encoded query, none of ``exclude``; ``rows``
        gains their rows. A compressed index's candidates are re-scored exactly from their
        histograms."""
        index = self._encoded().index
        scores, ids = index.search(vector, count + len(exclude))
        kept = [(int(i), float(s)) for i, s in zip(ids, scores) if int(i) not in exclude][:count]
        rows.update(self.store.images_by_id([i for i, _ in kept if i not in rows]))
        found = [(i, s) for i, s in kept if i in rows]  # removed meanwhile: left out
        if index.kind == "compressed" and found:
            exact = self._exact_vectors([i for i, _ in found], rows) @ vector[0]
            found = sorted(((i, float(s)) for (i, _), s in zip(found, exact)), key=lambda f: -f[1])
        return found

    def _exact_vectors(self, ids: list[int], rows: dict[int, dict]) -> np.ndarray:
        """The exact encoded vectors of indexed images, from their rows' histograms."""
        size = self.quantiser.size
        counts = np.stack([decode_words(rows[i]["words"], size) for i in ids]) if ids else np.zeros((0, size), np.uint32)
        return encode(counts, self.config.encoding, self._encoded().idf)

    def _ready_to_query(self, k: int, rerank: int, expand: bool = False) -> None:
        """Fail before any work when a query cannot be answered; pick up other writers' changes."""
        if k <= 0:
            raise RetrievalError(f"k must be positive, got {k}")
        if rerank < 0:
            raise RetrievalError(f"rerank must be >= 0, got {rerank}")
        if expand and rerank == 0:
            raise RetrievalError("query expansion uses verified results: it needs re-ranking (rerank > 0)")
        self._refresh()
        if self.quantiser is None and self._lock is None and writer_active(self.directory):  # another engine is writing
            raise VocabularyError(f"{self.directory}: the index is being built (its first images are being indexed); try again when that has finished")
        if self.quantiser is None:
            raise VocabularyError(f"{self.directory}: the index has no vocabulary yet; run 'dalf-retrieve index' to finish it")

    def summary(self) -> dict:
        """What is in the index, for ``dalf-retrieve info``: counts, sizes and the stored
        description, numbers as numbers (``NUMERIC_INFO``)."""
        size = sum(f.stat().st_size for f in self.directory.rglob("*") if f.is_file())
        info = self.store.info()
        return {
            "directory": str(self.directory),
            **self.store.counts(),
            "removed": len(self.store.exclusions()),
            "skipped": len(self.store.skipped()),
            "vocabulary": self.quantiser.size if self.quantiser else None,
            "link_pairs": self.store.link_count(),
            "disk_bytes": size,
            **{k: int(v) if k in NUMERIC_INFO else v for k, v in info.items() if k not in ("generation", "vectors_generation")},
        }

    def images(self) -> Iterator[IndexedImage]:
        """Every indexed image, by id, read page by page (memory does not grow with the index)."""
        for r in self.store.iter_images():
            yield IndexedImage(
                r["id"], r["path"], row_file(r), row_label(r), r["n_keypoints"], r["width"], r["height"], r["indexed_at"],
            )

    def close(self) -> None:
        self.store.close()
        self.features.close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def __enter__(self) -> RetrievalEngine:
        return self

    def __exit__(self, *exc: object) -> None:  # closed, writer lock freed, even after an error
        self.close()
