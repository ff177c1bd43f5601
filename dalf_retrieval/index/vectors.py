"""The first-stage vectors, kept in step with the database at a cost proportional to what
changed, not to the collection.

A checkpoint, ``vectors-<seq>.faiss`` and ``vectors-<seq>.npz`` (the idf and sizes it was
encoded with, and the ids removed from a compressed index that still holds them), is the
encoded collection as of change ``seq`` of the database's change log (``store``); opening
replays the changes made since onto it: added images are encoded with the checkpoint's idf,
removed ones dropped. SQLite stays the truth: a checkpoint is only ever derived data.

Policy (``Vectors.stale``, applied by the one writer after every update):
- a full rebuild, with the idf recomputed over the whole collection, when the collection
  has grown or shrunk by more than ``IDF_REFRESH`` (10%) since the idf was computed, when
  the search kind ``auto`` picks changes, when a compressed index has filtered more than
  ``REMOVED_SHARE`` of its vectors, or when an image was re-histogrammed; a compressed
  index keeps its training unless the collection is ``RETRAIN_GROWTH`` (4x) the size it was
  trained at. Rebuilds cost O(images) once per 10% of change: O(1) per image amortised.
- a new checkpoint after every rebuild, and when the log holds more than
  ``CHECKPOINT_SHARE`` (5%) of the collection, so that opening replays at most that much.
Between rebuilds the query and every image are weighted with the same idf, so results are
exactly those of an index built when that idf was computed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import save_npz
from .bovw import encode, idf_from_frequency
from .store import ADDED, REMOVED, Store
from .vector_index import TRAINING_IMAGES, VectorIndex, resolve_kind

IDF_REFRESH = 0.10
REMOVED_SHARE = 0.05
RETRAIN_GROWTH = 4
CHECKPOINT_SHARE = 0.05


@dataclass
class Vectors:
    """The searchable vectors and how they were encoded."""

    index: VectorIndex
    idf: np.ndarray
    idf_images: int  # images the idf was computed over
    trained_images: int  # images when the compressed index was trained (0: exact)
    seq: int  # the last change applied
    checkpoint: int  # the change the checkpoint it came from was written at (-1: none)
    vocabulary: str  # the vocabulary file the histograms were made with

    def stale(self, images: int, search: str) -> bool:
        """Whether the writer should rebuild rather than go on appending (the policy above)."""
        drift = abs(images - self.idf_images) > IDF_REFRESH * max(self.idf_images, 1)
        removed = len(self.index.removed) > REMOVED_SHARE * max(images, 1)
        return drift or removed or resolve_kind(search, images) != self.index.kind

    def due_checkpoint(self, images: int) -> bool:
        return self.checkpoint < 0 or self.seq - self.checkpoint > CHECKPOINT_SHARE * max(images, 1)


def files(directory: Path, seq: int) -> tuple[Path, Path]:
    return directory / f"vectors-{seq}.faiss", directory / f"vectors-{seq}.npz"


def build(store: Store, words: int, encoding: str, search: str, vocabulary: str, previous: Vectors | None = None) -> Vectors:
    """Encode every histogram with a fresh idf (two streaming passes; all of them need not fit
    in memory). A compressed index reuses ``previous``'s training while it still fits."""
    with store.snapshot():
        seq = store.last_change()
        frequency, images = np.zeros(words, np.int64), 0
        for _, counts in store.histograms(words):
            frequency += (counts > 0).sum(axis=0)
            images += len(counts)
        idf = idf_from_frequency(frequency, images)
        kind = resolve_kind(search, images)
        trained = 0
        if kind == "exact":
            index = VectorIndex.exact(words)
        elif previous is not None and previous.index.kind == "compressed" and images < RETRAIN_GROWTH * previous.trained_images:
            index, trained = previous.index.emptied(), previous.trained_images
        else:
            index, trained = VectorIndex.compressed(_training_vectors(store, words, encoding, idf), images), images
        for ids, counts in store.histograms(words):
            index.add(ids, encode(counts, encoding, idf))
    return Vectors(index, idf, images, trained, seq, -1, vocabulary)


def _training_vectors(store: Store, words: int, encoding: str, idf: np.ndarray) -> np.ndarray:
    ids = store.histogrammed_ids()
    picked = np.random.default_rng(0).choice(ids, min(len(ids), TRAINING_IMAGES), replace=False)
    _, counts = store.histograms_of(picked.tolist(), words)
    return encode(counts, encoding, idf)


def catch_up(vectors: Vectors, store: Store, words: int, encoding: str) -> bool:
    """Apply the changes logged since ``vectors.seq``; False when that cannot be done: a
    newer checkpoint exists (load it), or an image of a compressed index was
    re-histogrammed (it cannot be replaced in place: rebuild)."""
    with store.snapshot():
        if int(store.info().get("vectors_checkpoint", -1)) > vectors.seq:
            return False  # a newer checkpoint holds changes the log no longer has
        upto = store.last_change()
        changes = store.changes(vectors.seq, upto)
        if not changes:
            return True
        first: dict[int, int] = {}
        last: dict[int, int] = {}
        for image_id, change in changes:
            first.setdefault(image_id, change)
            last[image_id] = change
        was_there = [i for i, change in first.items() if change != ADDED]
        now_there = [i for i, change in last.items() if change != REMOVED]
        if vectors.index.kind == "compressed" and set(was_there) & set(now_there):
            return False
        ids, counts = store.histograms_of(now_there, words)
    vectors.index.remove(np.array(was_there, np.int64))
    vectors.index.add(ids, encode(counts, encoding, vectors.idf))
    vectors.seq = upto
    return True


def load(directory: Path, store: Store, words: int, encoding: str, vocabulary: str, reader: bool = False) -> Vectors | None:
    """The checkpoint the database names, caught up; None when there is none for this
    vocabulary or it needs a rebuild. A ``reader`` (never saves) keeps what it appends apart
    (``VectorIndex.keep_appends_apart``)."""
    for _ in range(3):  # a writer may replace the checkpoint between reading its name and its files
        info = store.info()
        if info.get("vectors_vocabulary") != vocabulary or "vectors_checkpoint" not in info:
            return None
        seq = int(info["vectors_checkpoint"])
        faiss_file, state_file = files(directory, seq)
        if not faiss_file.is_file() or not state_file.is_file():
            continue
        with np.load(state_file) as state:
            idf, removed, sizes = state["idf"], state["removed"], state["sizes"]
        index = VectorIndex.load(faiss_file, removed)
        if reader:
            index.keep_appends_apart()
        vectors = Vectors(index, idf, int(sizes[0]), int(sizes[1]), seq, seq, vocabulary)
        return vectors if catch_up(vectors, store, words, encoding) else None
    return None


def save(vectors: Vectors, directory: Path, store: Store) -> None:
    """Write ``vectors`` as the checkpoint, then drop the log it holds and older files."""
    faiss_file, state_file = files(directory, vectors.seq)
    vectors.index.save(faiss_file)
    save_npz(state_file, idf=vectors.idf, removed=vectors.index.removed,
             sizes=np.array([vectors.idf_images, vectors.trained_images], np.int64))
    store.set_info(vectors_checkpoint=vectors.seq, vectors_vocabulary=vectors.vocabulary)
    store.forget_changes(vectors.seq)
    vectors.checkpoint = vectors.seq
    for old in [*directory.glob("vectors-*.faiss"), *directory.glob("vectors-*.npz")]:
        if old not in (faiss_file, state_file):
            old.unlink(missing_ok=True)
