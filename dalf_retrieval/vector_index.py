"""FAISS inner-product search over encoded histograms; FAISS ids are SQLite image ids.

Two structures, both over the exact (float32) vectors:
- ``exact``: brute force (``IndexFlatIP``); memory-bound, about 130 ms a query at 100,000
  images of 2,000 words on 2 cores (8.5 ms at 300 words).
- ``hnsw``: an HNSW graph (M=32); a few ms a query, approximate. With 2,000 words it needs
  efSearch 512 to find 98% of what exact search finds (128 found 61-81%), and its build takes
  minutes at 100,000 images, after every change.
``auto`` picks ``hnsw`` from ``HNSW_MIN_IMAGES`` images on: below that, exact search costs
less than extracting the query's features. The index is rebuilt from
SQLite after every change (tf-idf weights depend on the whole collection), so FAISS never
has to delete, and ids never shift.
"""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from .atomic import write_atomically

SEARCH_KINDS = ("auto", "exact", "hnsw")
HNSW_MIN_IMAGES = 200_000
HNSW_M, HNSW_EF_CONSTRUCTION, HNSW_EF_SEARCH = 32, 80, 512


def resolve_kind(kind: str, size: int) -> str:
    """``auto`` -> ``exact`` or ``hnsw`` by collection size."""
    if kind not in SEARCH_KINDS:
        raise ValueError(f"unknown search kind {kind!r}")
    if kind == "auto":
        return "hnsw" if size >= HNSW_MIN_IMAGES else "exact"
    return kind


def _tune(index: faiss.Index) -> None:
    inner = faiss.downcast_index(index.index)
    if isinstance(inner, faiss.IndexHNSW):
        inner.hnsw.efSearch = HNSW_EF_SEARCH


class VectorIndex:
    """``IndexIDMap2`` over a flat or HNSW inner-product index of unit vectors."""

    def __init__(self, index: faiss.Index) -> None:
        self.index = index

    @classmethod
    def build(cls, ids: np.ndarray, vectors: np.ndarray, kind: str = "exact") -> VectorIndex:
        dim = vectors.shape[1]
        if resolve_kind(kind, len(ids)) == "hnsw":
            inner = faiss.IndexHNSWFlat(dim, HNSW_M, faiss.METRIC_INNER_PRODUCT)
            inner.hnsw.efConstruction = HNSW_EF_CONSTRUCTION
        else:
            inner = faiss.IndexFlatIP(dim)
        index = faiss.IndexIDMap2(inner)
        _tune(index)
        if len(ids):
            index.add_with_ids(np.ascontiguousarray(vectors, np.float32), np.asarray(ids, np.int64))
        return cls(index)

    @classmethod
    def load(cls, path: Path) -> VectorIndex:
        index = faiss.read_index(str(path))
        _tune(index)
        return cls(index)

    def save(self, path: Path) -> None:
        write_atomically(path, lambda tmp: faiss.write_index(self.index, str(tmp)))

    @property
    def kind(self) -> str:
        return "hnsw" if isinstance(faiss.downcast_index(self.index.index), faiss.IndexHNSW) else "exact"

    def __len__(self) -> int:
        return self.index.ntotal

    def search(self, vector: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (scores, ids); never more than exist, never FAISS's -1 padding."""
        k = min(k, len(self))
        if k == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        scores, ids = self.index.search(np.ascontiguousarray(vector.reshape(1, -1), np.float32), k)
        keep = ids[0] >= 0
        return scores[0][keep], ids[0][keep]

    def vectors(self, ids: list[int]) -> np.ndarray:
        """The stored vectors of ``ids`` (len(ids) x dim), as searched."""
        if not ids:
            return np.zeros((0, self.index.d), np.float32)
        return np.stack([self.index.reconstruct(int(i)) for i in ids])
