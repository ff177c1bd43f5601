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
    (``threads``): 1.7 ms a 1,024 x 384 pair (2-core EPYC), of which the product is 1.2."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    a = np.ascontiguousarray(a, np.float32)
    b = np.ascontiguousarray(b, np.float32)
    with one_blas_thread():
        distances = a @ (-2 * b).T  # -2 a.b, exactly -2 times the product (a power of two)
    distances += (a * a).sum(1)[:, None]  # in place: temporaries of this size cost more than the product
    distances += (b * b).sum(1)[None, :]
    rows = np.arange(len(a))
    nearest = distances.argmin(1)
    best = distances[rows, nearest]
    # b's nearest in a from column minima: numpy's argmin down columns copies the matrix (1.7
    # ms of a 1024 x 384 pair's 4.7). A row at its column's minimum is that column's nearest
    # unless an earlier row ties it there (binary descriptors tie often): argmin's first row
    column_min = distances.min(0)
    mutual = np.flatnonzero(best <= column_min[nearest])
    at_min = distances == column_min[None, :]
    tied = np.flatnonzero(at_min.sum(0) > 1)
    if len(tied):
        first = np.full(len(b), -1)
        first[tied] = at_min[:, tied].argmax(0)
        mutual = mutual[(first[nearest[mutual]] < 0) | (first[nearest[mutual]] == mutual)]
    distances[rows, nearest] = np.inf
    second = distances[mutual].min(1)
    keep = mutual[best[mutual] <= (ratio * ratio) * second]
    return np.stack([keep, nearest[keep]], axis=1).astype(np.int64)
