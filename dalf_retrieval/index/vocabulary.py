"""The visual vocabulary: K-Means centroids over descriptors sampled evenly per image.

K-Means is FAISS's (already a dependency): ten times faster than scikit-learn's with
k-means++ initialisation on 10,000 x 128 descriptors (0.1 s vs 1.1 s here), and seeded.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import faiss
import numpy as np

from ..errors import VocabularyError
from .training import trained

logger = logging.getLogger(__name__)

MIN_SAMPLES_PER_WORD = 5  # fewer descriptors per word than this gives a warning
# An index's vocabulary grows with its collection: at most one word per SAMPLES_PER_WORD
# descriptors available for training, retrained (from the stored features, no extraction)
# each time the collection supports one VOCABULARY_GROWTH times larger, and once more when
# it supports the full size: a few retrains over a collection's life, O(images) work in all.
SAMPLES_PER_WORD = 10
VOCABULARY_GROWTH = 2
KMEANS_ITERATIONS = 25


def sample_evenly(
    descriptor_sets: Iterable[np.ndarray], total: int, seed: int = 0, non_empty: int | None = None
) -> np.ndarray:
    """About ``total`` descriptors, the same number from every image (fewer from images that
    have fewer); images with no descriptors contribute nothing.

    ``descriptor_sets`` is read once, so it can be a generator that loads each image's
    descriptors from disk; then pass ``non_empty``, the number of images that have some.
    """
    if non_empty is None:
        descriptor_sets = list(descriptor_sets)
        non_empty = sum(1 for d in descriptor_sets if len(d))
    if non_empty == 0:
        return np.zeros((0, 128), np.float32)
    rng = np.random.default_rng(seed)
    per_image = max(1, int(np.ceil(total / non_empty)))
    picks = [d[rng.choice(len(d), min(per_image, len(d)), replace=False)] for d in descriptor_sets if len(d)]
    return np.ascontiguousarray(np.concatenate(picks).astype(np.float32))


def train_vocabulary(samples: np.ndarray, size: int, seed: int = 0) -> np.ndarray:
    """K-Means centroids (size x 128, float32) of the sampled descriptors (``training``)."""
    samples = np.ascontiguousarray(samples, np.float32)
    return trained("vocabulary", samples, (size, seed, KMEANS_ITERATIONS), lambda: _kmeans(samples, size, seed))


def _kmeans(samples: np.ndarray, size: int, seed: int) -> np.ndarray:
    if len(samples) < size:
        raise VocabularyError(
            f"only {len(samples)} descriptors for a vocabulary of {size} words; add images or use fewer words (vocab_size)"
        )
    if len(samples) < MIN_SAMPLES_PER_WORD * size:
        logger.warning("only %.1f descriptors per visual word; the vocabulary may be poor", len(samples) / size)
    kmeans = faiss.Kmeans(samples.shape[1], size, niter=KMEANS_ITERATIONS, seed=seed, verbose=False)
    kmeans.cp.min_points_per_centroid = 1  # our own warning above covers thin vocabularies
    kmeans.train(samples)
    return kmeans.centroids.astype(np.float32)


class Quantiser:
    """Assigns descriptors to their nearest visual word."""

    def __init__(self, centroids: np.ndarray) -> None:
        self.centroids = np.ascontiguousarray(centroids, dtype=np.float32)
        self._index = faiss.IndexFlatL2(self.centroids.shape[1])
        self._index.add(self.centroids)

    @property
    def size(self) -> int:
        return len(self.centroids)

    def words(self, descriptors: np.ndarray) -> np.ndarray:
        """Nearest word id per descriptor (N,) int64."""
        if len(descriptors) == 0:
            return np.zeros(0, np.int64)
        _, ids = self._index.search(np.ascontiguousarray(descriptors, dtype=np.float32), 1)
        return ids[:, 0]

    def counts(self, descriptors: np.ndarray) -> np.ndarray:
        """Word occurrence histogram (size,) uint32."""
        return np.bincount(self.words(descriptors), minlength=self.size).astype(np.uint32)
