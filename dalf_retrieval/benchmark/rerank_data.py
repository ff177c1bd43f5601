"""Synthetic re-ranking data for the scale benchmark: what a compact index stores per image
(``index.codec``), for every image of a collection too large to extract, and queries that
re-ranking has real work on.

Each object (``VIEWS`` views of consecutive image numbers, as in ``scale.Collection``) has
its own keypoints and codes; each view re-draws ``REDRAWN`` of the code bytes and moves the
keypoints by about a pixel. A query of an object carries the object's descriptors (its
codes decoded, plus noise) beside descriptors for the first stage, so re-ranking its
shortlist does what it does on real photos: mutual matching of every candidate, hundreds of
verified matches for the object's views, next to none for the others.
"""

from __future__ import annotations

import numpy as np

from dalf_model import Features

from ..index.codec import Codec
from ..index.features_store import compact_blob

REDRAWN = 0.25  # share of a view's code bytes drawn anew
JITTER = 1.0  # pixels a view's keypoints move by (standard deviation)
NOISE = 0.02  # added to a query's decoded descriptors
SIZE = (480, 640)  # (height, width) of every synthetic image


class RerankData:
    """Blobs and queries of a synthetic collection for ``codec`` (its keypoints per image).
    An object's keypoints and codes are slices of two random tables at a place its number
    hashes to (as ``scale.Collection`` draws words), so a million images take one pass of
    array operations, not a generator each."""

    def __init__(self, codec: Codec, dims: int, views: int, extracted: int, seed: int = 0) -> None:
        self.codec, self.dims, self.views, self.extracted, self.seed = codec, dims, views, extracted, seed
        rng = np.random.default_rng(seed)
        self.code_table = rng.integers(0, 256, 1 << 24, np.uint8)
        self.position_table = rng.uniform(0, 1, (1 << 20, 2))

    def _objects(self, numbers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints B x K x 2, codes B x K x bytes) of the objects of the image ``numbers``."""
        kept, size = self.codec.keypoints, self.codec.keypoints * self.codec.code_bytes
        objects = (np.asarray(numbers, np.int64) // self.views) * 2654435761
        codes = self.code_table[(objects[:, None] % (len(self.code_table) - size)) + np.arange(size)]
        spots = self.position_table[(objects[:, None] % (len(self.position_table) - kept)) + np.arange(kept)]
        return spots * [SIZE[1] - 1, SIZE[0] - 1], codes.reshape(len(objects), kept, self.codec.code_bytes)

    def _views(self, numbers: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints, codes) of one view of each image's object: ``REDRAWN`` of the code
        bytes drawn anew, the keypoints moved by ``JITTER``."""
        keypoints, codes = self._objects(numbers)
        redrawn = rng.random(codes.shape) < REDRAWN
        codes = np.where(redrawn, rng.integers(0, 256, codes.shape, np.uint8), codes)
        moved = np.clip(keypoints + rng.normal(0, JITTER, keypoints.shape), 0, [SIZE[1] - 1, SIZE[0] - 1])
        return moved.astype(np.float32), codes

    def blobs(self, numbers: np.ndarray, sha: str = "bulk-{}") -> list[tuple[str, bytes]]:
        """(sha256, blob) of each image number, as a compact index stores them."""
        rng = np.random.default_rng([self.seed, 0, int(numbers[0]) if len(numbers) else 0])
        keypoints, codes = self._views(numbers, rng)
        return [
            (sha.format(int(n)), compact_blob(k, c, self.codec.ident, self.dims, self.extracted, SIZE))
            for n, k, c in zip(numbers, keypoints, codes)
        ]

    def query(self, number: int, first_stage: Features) -> Features:
        """A query of image ``number``'s object (another view of it): ``first_stage``'s
        descriptors, as many of them as leave room for the object's own, and the object's."""
        rng = np.random.default_rng([self.seed, 1, number])
        keypoints, codes = (a[0] for a in self._views(np.array([number]), rng))
        descriptors = self.codec.decode(codes) + rng.normal(0, NOISE, (len(codes), self.dims)).astype(np.float32)
        room = max(0, len(first_stage) - len(codes))
        return Features(
            np.concatenate([first_stage.keypoints[:room], keypoints]).astype(np.float32),
            np.ones(room + len(codes), np.float32),
            np.concatenate([first_stage.descriptors[:room], descriptors]).astype(np.float32),
            SIZE,
        )
