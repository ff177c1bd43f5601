"""``FirstStage``: an index's vocabulary and its vectors, kept current with the database,
and the search that shortlists candidates for re-ranking.

The vocabulary (``vocabulary-<hash>.npy``) turns descriptors into word histograms; the
vectors (``vectors``: an idf and a FAISS index over every image's encoded histogram) are a
checkpoint that catches up with the change log, at a cost proportional to the change. This
object caches both for one engine and notices what other processes wrote."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np

from ..atomic import save_npy
from ..config import IndexConfig
from ..errors import VocabularyError
from ..results import Progress, Stage
from . import vectors
from .directory import UNREADABLE_ERRORS
from .bovw import encode
from .features_store import FeatureStore
from .rows import ImageRow
from .store import Store, decode_words
from .vocabulary import SAMPLES_PER_WORD, VOCABULARY_GROWTH, Quantiser, sample_evenly, train_vocabulary

logger = logging.getLogger(__name__)


class FirstStage:
    """The vocabulary and vectors of one index directory, for one engine."""

    def __init__(self, directory: Path, store: Store, features: FeatureStore, config: IndexConfig, read_only: bool):
        self.directory, self.store, self.features, self.config, self.read_only = directory, store, features, config, read_only
        self._quantiser: Quantiser | None = None
        self._vectors: vectors.Vectors | None = None
        self._generation = -1  # of the database when the vectors were last caught up

    # vocabulary ------------------------------------------------------------------------
    @property
    def quantiser(self) -> Quantiser | None:
        """The vocabulary the stored histograms were made with (None before the first)."""
        if self._quantiser is None:
            name = self.store.info().get("vocabulary_file")
            if name:
                try:
                    centroids = np.load(self.directory / name)
                except UNREADABLE_ERRORS as err:
                    problem = "is missing" if isinstance(err, FileNotFoundError) else f"is unreadable ({type(err).__name__})"
                    raise VocabularyError(
                        f"{self.directory}: the vocabulary file {name} {problem}; repairing the index retrains it", remedy="repair",
                    ) from None
                self._quantiser = Quantiser(centroids)
        return self._quantiser

    def vocabulary_size(self, rows: list[ImageRow] | None = None) -> int:
        """Words the stored features support: ``vocab_size``, but no more than one word per
        ``SAMPLES_PER_WORD`` descriptors available for training (at least 2), so a small
        collection gets a small vocabulary that grows with it."""
        keypoints = self.store.totals()[1] if rows is None else sum(r["n_keypoints"] for r in rows)
        available = min(self.config.sample, keypoints)
        return min(self.config.vocab_size, max(2, available // SAMPLES_PER_WORD))

    def outgrown(self) -> bool:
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

    def retrain(self, progress: Progress | None = None) -> None:
        """Train the vocabulary from the stored features (whatever the current one, even a
        damaged one), re-histogram every image and rebuild the vectors."""
        self._quantiser, self._vectors = None, None
        rows = self.store.images()
        if progress:
            progress(0, 0, Stage("training the vocabulary"))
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
                progress(done, len(rows), Stage("counting each image's words"))
        previous = self.store.info().get("vocabulary_file")
        self.store.set_words(words, vocabulary_file=name)
        self._quantiser = quantiser
        if previous and previous != name:
            (self.directory / previous).unlink(missing_ok=True)
        self.rebuild(progress=progress)

    # vectors ---------------------------------------------------------------------------
    def refresh(self) -> None:
        """Pick up what another process wrote since this one last looked: the changes alone
        (``vectors.catch_up``), or everything when the vocabulary changed."""
        generation = self.store.generation()
        if self._vectors is None or generation == self._generation:
            return
        if self.store.info().get("vocabulary_file") != self._vectors.vocabulary:
            self._vectors, self._quantiser = None, None
        elif not vectors.catch_up(self._vectors, self.store, self.quantiser.size, self.config.encoding):
            self._vectors = None
        self._generation = generation

    def vectors(self) -> vectors.Vectors:
        """The vectors in force: the checkpoint caught up with the database, or, where there
        is none (a new vocabulary, an update cut short), built in memory."""
        if self._vectors is None:
            generation = self.store.generation()
            vocabulary, words = self.store.info().get("vocabulary_file", ""), self.quantiser.size
            try:
                loaded = vectors.load(self.directory, self.store, words, self.config.encoding, vocabulary, self.read_only)
            except UNREADABLE_ERRORS as err:
                logger.warning("%s: the vector checkpoint is unreadable (%s); searching without it; "
                               "repairing the index rewrites it", self.directory, type(err).__name__)
                loaded = None
            if loaded is None:  # bounded memory at any size: a large collection's is compressed
                loaded = vectors.build(self.store, words, self.config.encoding, self.config.search, vocabulary)
                if self.read_only:
                    loaded.index.keep_appends_apart()
            self._vectors, self._generation = loaded, generation
        return self._vectors

    def forget_vectors(self) -> None:
        """Drop the cached vectors: the next search loads the checkpoint again."""
        self._vectors = None

    def update(self, progress: Progress | None = None) -> None:
        """Bring the vectors up to date after a change, at a cost proportional to the change;
        rebuild or write a checkpoint when the policy of ``vectors`` says so."""
        if self.quantiser is None:
            return
        if progress:
            progress(0, 0, Stage("updating the vectors"))
        self.refresh()
        current = self.vectors()
        images = len(current.index)  # caught up: every image with a histogram (counting them in SQL reads every row)
        if current.stale(images, self.config.search):
            self.rebuild(previous=current, progress=progress)
        elif current.due_checkpoint(images):
            vectors.save(current, self.directory, self.store)

    def rebuild(self, previous: vectors.Vectors | None = None, progress: Progress | None = None) -> None:
        """Re-encode every histogram with a fresh idf and write the checkpoint (``previous``:
        vectors whose compressed index's training may be kept)."""
        if progress:
            progress(0, 0, Stage("building the vectors"))
        self._vectors = None
        vocabulary = self.store.info().get("vocabulary_file", "")
        built = vectors.build(self.store, self.quantiser.size, self.config.encoding, self.config.search, vocabulary, previous)
        vectors.save(built, self.directory, self.store)
        self._vectors, self._generation = built, self.store.generation()

    def checkpoint_current(self) -> bool:
        """Whether a checkpoint for the current vocabulary exists (a log since it is fine)."""
        info = self.store.info()
        return "vectors_checkpoint" in info and info.get("vectors_vocabulary") == info.get("vocabulary_file")

    # search ----------------------------------------------------------------------------
    def encode_query(self, descriptors: np.ndarray) -> np.ndarray:
        """A query's encoded vector (1 x words), with the index's encoding and idf."""
        return encode(self.quantiser.counts(descriptors)[None], self.config.encoding, self.vectors().idf)

    def exact_vectors(self, ids: list[int], rows: dict[int, ImageRow]) -> np.ndarray:
        """The exact encoded vectors of indexed images, from their rows' histograms."""
        size = self.quantiser.size
        counts = np.stack([decode_words(rows[i]["words"], size) for i in ids]) if ids else np.zeros((0, size), np.uint32)
        return encode(counts, self.config.encoding, self.vectors().idf)

    def search(
        self, vector: np.ndarray, count: int, rows: dict[int, ImageRow], exclude: frozenset[int] = frozenset(),
        allowed: np.ndarray | None = None,
    ) -> list[tuple[int, float]]:
        """The ``count`` best (id, cosine) for an encoded query, none of ``exclude`` and, given
        ``allowed`` (a filter's sorted ids), only those; ``rows`` gains their rows. A compressed
        index's candidates are re-scored exactly from their histograms."""
        index = self.vectors().index
        scores, ids = index.search(vector, count + len(exclude), allowed)
        kept = [(int(i), float(s)) for i, s in zip(ids, scores) if int(i) not in exclude][:count]
        rows.update(self.store.images_by_id([i for i, _ in kept if i not in rows]))
        found = [(i, s) for i, s in kept if i in rows]  # removed meanwhile: left out
        if index.kind == "compressed" and found:
            exact = self.exact_vectors([i for i, _ in found], rows) @ vector[0]
            found = sorted(((i, float(s)) for (i, _), s in zip(found, exact)), key=lambda f: -f[1])
        return found
