"""Candidate correspondences between two images: mutual nearest neighbours of their
descriptors that also pass Lowe's ratio test."""

from __future__ import annotations

import numpy as np

from ..threads import one_blas_thread

RATIO = 0.95  # nearest / second-nearest distance; measured best of 0.85-1.0 with the verifier (docs/how-it-works.md)


def mutual_matches(a: np.ndarray, b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """M x 2 index pairs (row of ``a``, row of ``b``): each is the other's nearest neighbour
    and the nearest is at most ``ratio`` times the second nearest (in distance). One matrix
    of squared distances serves both directions, its product on one BLAS thread
    (``threads``): twice as fast as two FAISS k-NN searches alone, 6x with another process
    busy."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    a = np.ascontiguousarray(a, np.float32)
    b = np.ascontiguousarray(b, np.float32)
    with one_blas_thread():
        distances = a @ b.T
    distances *= -2  # in place: |a|^2 - 2 a.b + |b|^2 (temporaries of this size cost more than the product)
    distances += (a * a).sum(1)[:, None]
    distances += (b * b).sum(1)[None, :]
    rows = np.arange(len(a))
    nearest = distances.argmin(1)
    backward = distances.argmin(0)
    best = distances[rows, nearest]
    distances[rows, nearest] = np.inf
    second = distances.min(1)
    keep = np.flatnonzero((backward[nearest] == rows) & (best <= (ratio * ratio) * second))
    return np.stack([keep, nearest[keep]], axis=1).astype(np.int64)
