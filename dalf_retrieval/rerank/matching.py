"""Candidate correspondences between two images: mutual nearest neighbours of their
descriptors that also pass Lowe's ratio test."""

from __future__ import annotations

import numpy as np

RATIO = 0.9  # nearest / second-nearest distance; DALF's descriptors are tightly packed


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a) x len(b)) squared Euclidean distances, float32, clipped at 0."""
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d, 0.0, out=d)


def mutual_matches(a: np.ndarray, b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """M x 2 index pairs (row of ``a``, row of ``b``): each is the other's nearest neighbour
    and the nearest is at most ``ratio`` times the second nearest (in distance)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    d = squared_distances(a, b)
    nearest = d.argmin(1)
    mutual = d.argmin(0)[nearest] == np.arange(len(a))
    two = np.partition(d, 1, axis=1)[:, :2]
    passes = two[:, 0] <= (ratio * ratio) * two[:, 1]
    rows = np.flatnonzero(mutual & passes)
    return np.stack([rows, nearest[rows]], axis=1)
