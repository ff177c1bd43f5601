"""FAISS inner-product search over encoded histograms; FAISS ids are SQLite image ids."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from .atomic import write_atomically


class VectorIndex:
    """``IndexIDMap2(IndexFlatIP)``: exact cosine search on L2-normalised vectors."""

    def __init__(self, dim: int) -> None:
        self.index = faiss.IndexIDMap2(faiss.IndexFlatIP(dim))

    @classmethod
    def build(cls, ids: np.ndarray, vectors: np.ndarray) -> VectorIndex:
        index = cls(vectors.shape[1])
        if len(ids):
            index.index.add_with_ids(np.ascontiguousarray(vectors, np.float32), np.asarray(ids, np.int64))
        return index

    @classmethod
    def load(cls, path: Path) -> VectorIndex:
        loaded = cls.__new__(cls)
        loaded.index = faiss.read_index(str(path))
        return loaded

    def save(self, path: Path) -> None:
        write_atomically(path, lambda tmp: faiss.write_index(self.index, str(tmp)))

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
