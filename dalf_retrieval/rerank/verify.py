"""A verifier of correspondences that tolerates non-rigid deformation.

A folded bag or crumpled sheet has no homography, but bending keeps neighbourhoods: the
matches near a correct match in one image are, for the most part, also near it in the
other. A match is kept when at least ``min_shared`` of its ``neighbours`` nearest matches in
the query are also among its ``neighbours`` nearest in the candidate. Wrong matches scatter
at random and rarely share neighbours (though with few matches, say under 30, random
positions share 2 of 8 by chance often enough to pass). Cost: two M x M distance matrices
for M matches.
"""

from __future__ import annotations

import numpy as np

NEIGHBOURS = 8
MIN_SHARED = 2


def _nearest_sets(points: np.ndarray, k: int) -> np.ndarray:
    """M x M bool: [i, j] = j is among the k nearest other points of i."""
    d = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    nearest = np.argpartition(d, k - 1, axis=1)[:, :k]
    sets = np.zeros(d.shape, bool)
    np.put_along_axis(sets, nearest, True, axis=1)
    return sets


def consistent_matches(
    query_xy: np.ndarray, candidate_xy: np.ndarray, neighbours: int = NEIGHBOURS, min_shared: int = MIN_SHARED
) -> np.ndarray:
    """Bool mask over matches (query_xy[i] <-> candidate_xy[i]) whose neighbourhoods agree."""
    m = len(query_xy)
    if m <= neighbours:
        return np.zeros(m, bool)
    shared = (_nearest_sets(np.asarray(query_xy, np.float32), neighbours)
              & _nearest_sets(np.asarray(candidate_xy, np.float32), neighbours)).sum(1)
    return shared >= min_shared
