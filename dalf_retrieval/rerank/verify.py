"""A verifier of correspondences that tolerates non-rigid deformation.

A folded bag or crumpled sheet has no homography, but bending keeps neighbourhoods: the
matches near a correct match in one image are, for the most part, also near it in the
other. A match is kept when its ``neighbours`` nearest matches in the query and its
``neighbours`` nearest in the candidate share at least ``min_shared`` more than chance
would give. Of M matches at random positions, two sets of k share k^2 / (M - 1) on average:
with 25 matches, 2.7 of 8, so a fixed threshold of 2 passes unrelated images, whose 20-odd
chance matches then outscore weak true ones (an unmasked query's background matches such
noise in every candidate). Cost: two 2-D k-NN searches of M points for M matches, about
1 ms each at M = 1,000 with a k-d tree.
"""

from __future__ import annotations

import numpy as np

NEIGHBOURS = 8
MIN_SHARED = 2


def _nearest(points: np.ndarray, k: int) -> np.ndarray:
    """M x k indices of each point's k nearest other points (exact, by a k-d tree: 2-3x
    faster than FAISS's brute force at 1,000 points in 2-D)."""
    from scipy.spatial import cKDTree  # here: scipy.spatial takes most of a second to import

    _, ids = cKDTree(points).query(points, k + 1)
    mine = ids == np.arange(len(points))[:, None]  # drop the point itself (or a twin in its place)
    keep = np.where(mine.any(1, keepdims=True), ~mine, np.arange(k + 1)[None, :] < k)
    return ids[keep].reshape(len(points), k)


def consistent_matches(
    query_xy: np.ndarray, candidate_xy: np.ndarray, neighbours: int = NEIGHBOURS, min_shared: int = MIN_SHARED
) -> np.ndarray:
    """Bool mask over matches (query_xy[i] <-> candidate_xy[i]) whose neighbourhoods agree
    beyond chance."""
    m = len(query_xy)
    if m <= neighbours:
        return np.zeros(m, bool)
    in_query, in_candidate = _nearest(query_xy, neighbours), _nearest(candidate_xy, neighbours)
    shared = (in_query[:, :, None] == in_candidate[:, None, :]).any(-1).sum(1)
    by_chance = neighbours * neighbours / (m - 1)
    return shared >= min_shared + by_chance
