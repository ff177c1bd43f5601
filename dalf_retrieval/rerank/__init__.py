"""Re-ranking a shortlist by deformation-tolerant local matching.

The first stage (one BoVW vector per image) shortlists candidates; each is then scored by
matching the query's stored-resolution local features against the candidate's: mutual
nearest neighbours with a ratio test (``matching``), kept only where their neighbourhoods
agree in both images (``verify``). The fused score is the number of verified matches plus
the first-stage cosine, which only breaks ties.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from dalf_model import Features

from .matching import mutual_matches
from .verify import consistent_matches

DEFAULT_SHORTLIST = 100  # candidates re-scored per query (0: the plain first stage)


def verified_matches(query: Features, candidate: Features) -> np.ndarray:
    """K x 2 (query row, candidate row) correspondences that survive verification."""
    pairs = mutual_matches(query.descriptors, candidate.descriptors)
    keep = consistent_matches(query.keypoints[pairs[:, 0]], candidate.keypoints[pairs[:, 1]])
    return pairs[keep]


def rerank(
    query: Features, shortlist: Sequence[tuple[int, float]], load: Callable[[int], Features]
) -> list[tuple[int, float, int]]:
    """(id, fused score, verified matches) for a shortlist of (id, first-stage score), best
    first; ``load`` gives a candidate's stored features."""
    scored = []
    for image_id, score in shortlist:
        verified = len(verified_matches(query, load(image_id)))
        scored.append((image_id, verified + score, verified))
    return sorted(scored, key=lambda item: -item[1])


__all__ = ["DEFAULT_SHORTLIST", "rerank", "verified_matches"]
