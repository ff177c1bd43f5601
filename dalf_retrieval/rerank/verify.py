"""A verifier of correspondences that tolerates non-rigid deformation.

A folded bag or crumpled sheet has no homography, but bending keeps neighbourhoods: the
matches near a correct match in one image are, for the most part, also near it in the
other, and over a small neighbourhood the deformation is nearly affine. Two tests, in turn:

1. **Shared neighbours.** A match is kept when its ``neighbours`` nearest matches in the
   query and its ``neighbours`` nearest in the candidate share at least ``min_shared`` more
   than chance would give. Of M matches at random positions, two sets of k share
   k^2 / (M - 1) on average: with 25 matches, 2.7 of 8, so a fixed threshold of 2 passes
   unrelated images, whose 20-odd chance matches then outscore weak true ones.
2. **Locally affine.** Chance matches that cluster on both sides (a textured patch of a
   whole photo's clutter matching a textured patch of a candidate) pass the first test, as
   their neighbourhoods are each other's. Of the matches kept, each must then land where the
   affine map fitted to its ``neighbours`` nearest kept matches (least squares, in the query's
   pixels) puts it, within ``AFFINE_TOLERANCE`` times those neighbours' spread in the
   candidate: a smooth deformation moves neighbours together, a cluster of chance matches
   scatters them. On the hard preset's whole photos (tuning seed) the unrelated candidates in
   a top 20 went from a median of 13 verified matches to 8, the relevant ones from 29.5 to 28.
   A set of at most ``neighbours`` kept matches is checked with all the others as each one's
   neighbours, and one under ``MIN_AFFINE_SET`` is rejected: unchecked, such handfuls of
   chance matches outscored the weak true ones (tuning seed: whole photos 72.75 -> 75.35 AUC,
   masked 79.90 -> 83.44).

Cost: two 2-D k-NN searches of M points for M matches, about 1 ms each at M = 1,000 with a
k-d tree, and one more with a batch of 3 x 3 solves for the matches the first test kept.
"""

from __future__ import annotations

import numpy as np

NEIGHBOURS = 8
MIN_SHARED = 2
AFFINE_TOLERANCE = 0.5  # a match's distance from its neighbours' affine prediction, in units of their spread (one value tried, on the tuning seed)
MIN_AFFINE_SET = 5  # fewer kept matches cannot check each other (an affine fit needs 3 neighbours, 4 leave one to spare): none kept


def _nearest(points: np.ndarray, k: int) -> np.ndarray:
    """M x k indices of each point's k nearest other points (exact, by a k-d tree: 2-3x
    faster than FAISS's brute force at 1,000 points in 2-D)."""
    from scipy.spatial import cKDTree  # here: scipy.spatial takes most of a second to import

    _, ids = cKDTree(points).query(points, k + 1)
    mine = ids == np.arange(len(points))[:, None]  # drop the point itself (or a twin in its place)
    keep = np.where(mine.any(1, keepdims=True), ~mine, np.arange(k + 1)[None, :] < k)
    return ids[keep].reshape(len(points), k)


def shared_neighbours(
    query_xy: np.ndarray, candidate_xy: np.ndarray, neighbours: int = NEIGHBOURS, min_shared: int = MIN_SHARED
) -> np.ndarray:
    """Bool mask over matches whose neighbourhoods in the two images share beyond chance
    (test 1; its chance level is what ``confidence`` models)."""
    m = len(query_xy)
    if m <= neighbours:
        return np.zeros(m, bool)
    in_query, in_candidate = _nearest(query_xy, neighbours), _nearest(candidate_xy, neighbours)
    shared = (in_query[:, :, None] == in_candidate[:, None, :]).any(-1).sum(1)
    by_chance = neighbours * neighbours / (m - 1)
    return shared >= min_shared + by_chance


def locally_affine(
    query_xy: np.ndarray, candidate_xy: np.ndarray, neighbours: int = NEIGHBOURS, tolerance: float = AFFINE_TOLERANCE
) -> np.ndarray:
    """Bool mask over matches that lie where the affine map of their ``neighbours`` nearest
    matches (in the query) predicts them in the candidate, within ``tolerance`` times those
    neighbours' median distance from their centroid there (test 2). A set of at most
    ``neighbours`` matches is checked with all the others as each one's neighbours; one of
    fewer than ``MIN_AFFINE_SET`` cannot be checked and is rejected."""
    m = len(query_xy)
    if m < MIN_AFFINE_SET:
        return np.zeros(m, bool)
    neighbours = min(neighbours, m - 1)
    query, candidate = query_xy.astype(np.float64), candidate_xy.astype(np.float64)
    near = _nearest(query, neighbours)
    offsets = query[near] - query[:, None, :]  # the neighbours about the match: the fit's constant term predicts the match
    design = np.concatenate([offsets, np.ones((m, neighbours, 1))], axis=2)
    normal = design.transpose(0, 2, 1) @ design
    reach = np.maximum(np.median(np.linalg.norm(offsets, axis=2), axis=1), 1.0)
    normal += 1e-6 * (reach**2)[:, None, None] * np.eye(3)  # neighbours on a line: a tiny ridge keeps the solve defined
    around = candidate[near]  # the neighbours' positions in the candidate
    fit = np.linalg.solve(normal, design.transpose(0, 2, 1) @ around)
    spread = np.median(np.linalg.norm(around - around.mean(1, keepdims=True), axis=2), axis=1)
    return np.linalg.norm(fit[:, 2, :] - candidate, axis=1) <= tolerance * np.maximum(spread, 1.0)


def consistent_matches(
    query_xy: np.ndarray, candidate_xy: np.ndarray, neighbours: int = NEIGHBOURS, min_shared: int = MIN_SHARED
) -> np.ndarray:
    """Bool mask over matches (query_xy[i] <-> candidate_xy[i]) that pass both tests: shared
    neighbours beyond chance, then locally affine among those kept."""
    keep = shared_neighbours(query_xy, candidate_xy, neighbours, min_shared)
    kept = np.flatnonzero(keep)
    keep[kept] = locally_affine(query_xy[kept], candidate_xy[kept], neighbours)
    return keep
