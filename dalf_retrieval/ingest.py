"""``Ingest``: how images enter an index, in order: scan -> pending -> batch -> commit ->
``finish``.

SQLite is the source of truth: images are committed in small batches (``Batch``), their
features first and then their rows, with the changes logged, so a crash loses at most the
batch in flight and never a committed image. ``finish`` brings what derives from the rows
up to date once per update: the vocabulary (when the collection has outgrown it), the
vectors, and the links of the new images."""

from __future__ import annotations

import logging
import os
import sqlite3
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import cv2
import numpy as np

from dalf_model import Features, ImageError, MaskError
from dalf_model.atomic import out_of_room
from dalf_model.image_io import load_image
from dalf_model.weights import file_sha256

from .errors import RetrievalError
from .index import guarded_sqlite
from .index.compaction import Compaction
from .index.features_store import FeatureStore
from .index.first_stage import FirstStage
from .index.rows import ImageRow
from .index.store import Store, encode_words, now
from .linking import Linker
from .results import AddReport, FolderScan, Progress
from .scan import ImageEntry, check_patterns, entry_for, matches_pattern, row_file, scan_images, shown_name, valid_name

logger = logging.getLogger(__name__)

COMMIT_IMAGES, COMMIT_SECONDS = 100, 0.25  # a batch of images committed together (``Batch``)

# what reading or extracting one image may raise: the image is skipped (``skipped``). The
# image's own faults (unreadable, bad mask, too large for memory) are always its own; a
# torch or OpenCV failure may be the image's or the machine's, and ``FAULTS_IN_A_ROW`` of
# the same one in a row stop the update (``Faults``)
IMAGE_ERRORS = (ImageError, MaskError, MemoryError)
EXTRACTION_ERRORS = (*IMAGE_ERRORS, RuntimeError, cv2.error)
FAULTS_IN_A_ROW = 3


class ExtractionFault(RetrievalError):
    """Extraction failed on several images in a row with the same error: a fault of the
    extractor or the machine, not of the images."""


def skipped(err: BaseException, path: str | os.PathLike) -> Skipped:
    """The image at ``path`` skipped after reading or extracting it raised ``err`` (one of
    ``EXTRACTION_ERRORS``): why, in the same words wherever the extraction ran, and for an
    error that is not the image's own, that error (``Skipped.fault``)."""
    if isinstance(err, (ImageError, MaskError)):
        return Skipped(str(err).removeprefix(f"{path}: "))
    detail = str(err).strip().splitlines()[0] if str(err).strip() else "no details"  # out of memory, a torch or OpenCV failure
    error = f"{type(err).__name__}: {detail[:200]}"
    return Skipped(f"extraction failed ({error})", None if isinstance(err, IMAGE_ERRORS) else error)


class Faults:
    """Extraction failures that are not the images' own, in a row: ``FAULTS_IN_A_ROW`` with
    the same error stop the update with ``ExtractionFault`` (a broken install or a failing
    machine must not turn every image into "skipped")."""

    def __init__(self) -> None:
        self.error: str | None = None
        self.count = 0

    def extracted(self) -> None:
        """An image extracted: the run of failures is broken."""
        self.error, self.count = None, 0

    def failed(self, skip: Skipped) -> None:
        """An image skipped; raises when it makes ``FAULTS_IN_A_ROW`` of the same fault."""
        if skip.fault is None:
            return
        self.count = self.count + 1 if skip.fault == self.error else 1
        self.error = skip.fault
        if self.count >= FAULTS_IN_A_ROW:
            raise ExtractionFault(f"extraction failed on {self.count} images in a row with the same error, so it is not "
                                  f"theirs: {self.error}")


def moved_here(twin: ImageRow, entry: ImageEntry) -> bool:
    """Whether ``entry`` is the indexed ``twin`` (the same content) moved: the twin's file is
    gone, and both have a mask or neither (a mask's content is not compared)."""
    return not os.path.lexists(row_file(twin)) and (twin["mask_path"] is None) == (entry.mask is None)


def disk_full(err: BaseException) -> bool:
    """Whether a write failed for want of space (the OS's error, a short write, or SQLite's)."""
    return out_of_room(err) or guarded_sqlite.is_full(err)


class Outcome(Enum):
    """What preparing one image did, when it was not skipped."""

    BATCHED = "batched"  # read, extracted, waiting in the batch to be committed
    UNCHANGED = "unchanged"  # indexed already with this content
    MOVED = "moved"  # indexed already elsewhere, a file that is gone: re-keyed here, its features kept


@dataclass(frozen=True)
class Skipped:
    """An image that cannot be indexed, and why; ``fault``: the error, when it is not the image's own."""

    reason: str
    fault: str | None = None


@dataclass(frozen=True)
class FileCheck:
    """A file against the row that indexed it: whether it still holds that content, its
    stat, its sha256 where it had to be computed, and whether only its stat changed."""

    unchanged: bool
    stat: os.stat_result
    sha256: str | None
    stat_changed: bool = False


@dataclass(frozen=True)
class Prepared:
    """An image read and extracted, waiting in a ``Batch`` to be committed."""

    entry: ImageEntry
    sha: str
    stat: os.stat_result
    features: Features
    existing: ImageRow | None  # the row of the file's previous content, replaced on commit


@dataclass
class Batch:
    """Images committed together, one fsync for all: at most ``COMMIT_IMAGES`` of them, or
    as many as ``COMMIT_SECONDS`` of reading and extraction gave (a few DALF images: batches
    pay off where features are given and an image costs milliseconds), so that a crash or
    Ctrl-C loses little work (it is redone by the next run) and never a committed image."""

    images: list[Prepared] = field(default_factory=list)
    started: float = 0.0

    def add(self, prepared: Prepared) -> None:
        if not self.images:
            self.started = time.monotonic()
        self.images.append(prepared)

    def key_of(self, sha: str) -> str | None:
        """The key of the image in the batch with this content, if any."""
        return next((p.entry.key for p in self.images if p.sha == sha), None)

    def full(self) -> bool:
        return len(self.images) >= COMMIT_IMAGES or (bool(self.images) and time.monotonic() - self.started >= COMMIT_SECONDS)

    def take(self) -> list[Prepared]:
        images, self.images = self.images, []
        return images


def check_file(row: ImageRow | None, path: Path) -> FileCheck:
    """Whether the file at ``path`` still holds what ``row`` indexed (None: nothing yet):
    the same size and modification time, so that re-indexing a large folder reads no file,
    or else the same sha256 (``stat_changed``: the row's size and time are then out of
    date). OSError when the file cannot be read."""
    stat = path.stat()
    if row is None or (row.get("file_size") == stat.st_size and row.get("file_mtime_ns") == stat.st_mtime_ns):
        return FileCheck(row is not None, stat, None)  # a row that recorded neither (features given, no file read) is hashed
    sha = file_sha256(path)
    return FileCheck(sha == row["sha256"], stat, sha, stat_changed=sha == row["sha256"])


class Ingest:
    """Adding images to one index, which the caller holds for writing."""

    def __init__(
        self, directory: Path, store: Store, features: FeatureStore, first_stage: FirstStage, compaction: Compaction,
        linker: Linker, extract: Callable[[np.ndarray, object], Features],
    ):
        self.directory, self.store, self.features, self.first_stage = directory, store, features, first_stage
        self.compaction, self.linker, self.extract = compaction, linker, extract

    def scan_folder(self, folder: str | os.PathLike, exclude: Sequence[str] = (), include_removed: bool = False) -> FolderScan:
        """The images under ``folder`` an update indexes: all but those matching one of the
        ``exclude`` globs (``scan.matches_pattern``) and, unless ``include_removed``, those
        removed on purpose. Left out is not removed: an indexed file a pattern matches stays."""
        check_patterns(exclude)
        self.features.require()  # lost or damaged: refused before an update that would report its images unchanged
        root = Path(os.path.abspath(folder))
        if not root.is_dir():
            raise RetrievalError(f"{shown_name(str(folder))}: not a directory")
        if not valid_name(str(root)):
            raise RetrievalError(f"{shown_name(str(root))}: the folder's name is not valid UTF-8; rename it to index it")
        everything = scan_images(root)
        removed = set() if include_removed else {r["path"] for r in self.store.exclusions(str(root))}
        left_out = {e.key for e in everything if e.key in removed or matches_pattern(e.key, exclude)}
        return FolderScan(root, [e for e in everything if e.key not in left_out], {e.key for e in everything}, sorted(left_out))

    def index_folder(self, folder: str | os.PathLike, prune: bool, progress: Progress | None, exclude: Sequence[str],
                     include_removed: bool) -> AddReport:
        """Index every image under ``folder`` ``scan_folder`` keeps; ``prune`` forgets files gone."""
        scan = self.scan_folder(folder, exclude, include_removed)
        removed = self.prune(scan, save=False) if prune else []
        report = self.add_entries(scan.entries, scan.root, progress)
        report.removed, report.excluded = removed, scan.excluded
        return report

    def prune(self, scan: FolderScan, save: bool = True) -> list[str]:
        """Forget the rows of files under the scanned root that are no longer there, and the
        recorded removals of such files; their keys. ``save=False`` leaves the vectors to
        the end of the update."""
        root = str(scan.root)
        self.store.forget_exclusions([(root, r["path"]) for r in self.store.exclusions(root) if r["path"] not in scan.present])
        return self.forget([r for r in self.store.images(root) if r["path"] not in scan.present], save=save)

    def pending(self, entries: list[ImageEntry], root: Path, refresh_stats: bool) -> list[ImageEntry]:
        """The entries an update would extract: all but those indexed under ``root`` with
        the same content (a file that cannot be read is pending, so that its reason is
        recorded); with ``refresh_stats``, rows whose file only changed its stat are brought
        up to date so the next run reads no file."""
        indexed = {r["path"]: r for r in self.store.images(str(root))}
        todo = []
        for entry in entries:
            try:
                checked = check_file(indexed.get(entry.key), entry.path)
            except OSError:
                todo.append(entry)
                continue
            if checked.stat_changed and refresh_stats:
                self.store.update_file_stat(indexed[entry.key]["id"], checked.stat)
            if not checked.unchanged:
                todo.append(entry)
        return todo

    def record_skipped(self, skipped: dict[str, str], root: Path) -> None:
        """Record images (key -> reason) that could not be indexed."""
        for key, reason in skipped.items():
            self.store.record_skip(str(root), key, reason)
            logger.warning("%s: skipped: %s", root / key, reason)

    def add_files(self, paths: Iterable[str | os.PathLike], root: str | os.PathLike | None, progress: Progress | None) -> AddReport:
        """Index image files, keyed relative to ``root`` (default: their common folder)."""
        files = [Path(os.path.abspath(p)) for p in paths]
        if not files:
            return AddReport.empty()
        base = Path(os.path.abspath(root)) if root is not None else Path(os.path.commonpath([f.parent for f in files]))
        return self.add_entries([entry_for(f, base) for f in files], base, progress)

    def add_entries(
        self, entries: list[ImageEntry], root: Path, progress: Progress | None, given: dict[str, Features] | None = None,
        finish: bool = True,
    ) -> AddReport:
        """Index ``entries`` under ``root`` batch by batch (features extracted, unless
        ``given`` by key), then ``finish`` unless told not to. A full disk keeps what was
        committed and says so."""
        missing = [e.key for e in entries if given is not None and e.key not in given]
        if missing:
            raise RetrievalError(f"no features given for {', '.join(missing[:3])}")
        self.features.require()
        report = AddReport.empty()
        batch, faults = Batch(), Faults()
        try:
            for done, entry in enumerate(entries, 1):
                outcome = self.prepare(entry, str(root), batch, None if given is None else given[entry.key])
                if outcome is Outcome.UNCHANGED:
                    report.unchanged.append(entry.key)
                elif outcome is Outcome.MOVED:
                    report.moved.append(entry.key)
                elif outcome is Outcome.BATCHED:
                    faults.extracted()
                elif isinstance(outcome, Skipped):
                    shown = shown_name(entry.key)
                    report.skipped[shown] = outcome.reason
                    self.record_skipped({shown: outcome.reason}, root)
                    try:
                        faults.failed(outcome)
                    except ExtractionFault as err:
                        added = len(report.added) + len(self.commit(batch, str(root)))
                        raise ExtractionFault(f"{err}; the {added} images indexed before are kept") from None
                if batch.full():
                    report.added += self.commit(batch, str(root))
                if progress:
                    progress(done, len(entries), shown_name(entry.key))
            report.added += self.commit(batch, str(root))
            if finish:
                self.finish(progress)
        except (OSError, sqlite3.OperationalError) as err:
            if not disk_full(err):
                raise
            raise RetrievalError(
                f"{self.directory}: the disk is full; the {len(report.added)} images indexed before are kept, "
                "and the next run goes on from there once there is room"
            ) from None
        return report

    def finish(self, progress: Progress | None = None) -> None:
        """The end of an update: retrain the vocabulary when the collection outgrew it, else
        bring the vectors up to date (new images, or an earlier run cut short); make the
        stored features compact when it is time (``index.compaction``); then link the
        images that have no links yet."""
        if self.first_stage.outgrown():
            self.first_stage.retrain(progress)
        else:
            self.first_stage.update(progress)
        if self.compaction.due():
            self.compaction.run(progress)
        self.linker.link_pending(progress)

    def prepare(self, entry: ImageEntry, root: str, batch: Batch, features: Features | None = None) -> Outcome | Skipped:
        """Read one file and extract its features (unless given) into ``batch``."""
        if not valid_name(entry.key):
            return Skipped("its name is not valid UTF-8; rename the file to index it")
        existing = self.store.image(root, entry.key)
        try:
            checked = check_file(existing, entry.path)
            if checked.stat_changed:
                self.store.update_file_stat(existing["id"], checked.stat)
            if checked.unchanged:
                return Outcome.UNCHANGED
            sha = checked.sha256 or file_sha256(entry.path)
        except OSError as err:
            return Skipped(f"cannot read file ({err.strerror})")
        twin = self.store.image_with_sha(sha)
        if twin is not None and (existing is None or twin["id"] != existing["id"]):
            if existing is None and moved_here(twin, entry):
                mask = entry.mask.relative_to(root).as_posix() if entry.mask else None
                self.store.move_image(twin["id"], root, entry.key, entry.label, mask, checked.stat)
                return Outcome.MOVED
            return Skipped(f"duplicate of {twin['path']}")
        if batch.key_of(sha) is not None:
            return Skipped(f"duplicate of {batch.key_of(sha)}")
        try:
            if features is None:
                features = self.extract(load_image(entry.path), entry.mask)
        except EXTRACTION_ERRORS as err:
            return skipped(err, entry.path)
        batch.add(Prepared(entry, sha, checked.stat, features, existing))
        return Outcome.BATCHED

    def commit(self, batch: Batch, root: str) -> list[str]:
        """Index the images of ``batch`` and empty it: their features in one transaction,
        then their rows in one (a crash between leaves unused features, which ``check``
        finds); returns their keys. A changed file's old row goes first."""
        if not batch.images:
            return []
        images, quantiser = batch.take(), self.first_stage.quantiser
        self.forget([p.existing for p in images if p.existing is not None], save=False)  # vectors are saved at the end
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

    def forget(self, rows: list[ImageRow], save: bool = True, keep_out: bool = False) -> list[str]:
        """Forget rows (and features no other row shares); their keys. ``save`` brings the
        vectors up to date; ``keep_out`` records them as removed on purpose."""
        if not rows:
            return []
        self.store.remove_images([r["id"] for r in rows], exclude=[(r["root"], r["path"]) for r in rows] if keep_out else ())
        for r in rows:
            if self.store.image_with_sha(r["sha256"]) is None:
                self.features.remove(r["sha256"])
        if save:
            self.first_stage.update()
        return [r["path"] for r in rows]
