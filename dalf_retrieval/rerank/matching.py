"""Candidate correspondences between two images: mutual nearest neighbours of their
descriptors that also pass Lowe's ratio test."""

from __future__ import annotations

import faiss
import numpy as np

RATIO = 0.95  # nearest / second-nearest distance; measured best of 0.85-1.0 with the verifier (docs/how-it-works.md)


def mutual_matches(a: np.ndarray, b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """M x 2 index pairs (row of ``a``, row of ``b``): each is the other's nearest neighbour
    and the nearest is at most ``ratio`` times the second nearest (in distance). FAISS's
    exact k-NN does the search (4x faster than numpy's argmin and partition here)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    a = np.ascontiguousarray(a, np.float32)
    b = np.ascontiguousarray(b, np.float32)
    forward_d, forward = faiss.knn(a, b, 2)  # squared distances
    _, backward = faiss.knn(b, a, 1)
    nearest = forward[:, 0]
    mutual = backward[nearest, 0] == np.arange(len(a))
    passes = forward_d[:, 0] <= (ratio * ratio) * forward_d[:, 1]
    rows = np.flatnonzero(mutual & passes)
    return np.stack([rows, nearest[rows]], axis=1).astype(np.int64)
