"""Re-ranking a shortlist by deformation-tolerant local matching.

The first stage (one BoVW vector per image) shortlists candidates; each is then scored by
matching the query's stored-resolution local features against the candidate's: mutual
nearest neighbours with a ratio test (``matching``), kept only where their neighbourhoods
agree in both images (``verify``). The fused score is the number of verified matches plus
the first-stage cosine, which only breaks ties; the count's significance against its chance
level for the pair says whether the hit is confident (``confidence``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from dalf_model import Features

from ..config import DEFAULT_SHORTLIST  # noqa: F401  (re-exported: the shortlist re-ranked)
from ..threads import map_candidates
from .confidence import away_from_border, is_confident, significance
from .matching import mutual_matches
from .verify import consistent_matches



@dataclass(frozen=True)
class Evidence:
    """What matching one candidate against the query found."""

    pairs: np.ndarray  # K x 2 (query row, candidate row) verified correspondences
    matches: int  # the mutual matches the verifier looked at
    interior: int = 0  # verified pairs whose two keypoints lie away from their image's border (``confidence``)
    crowding: float = 1.0  # the query's keypoints over its budget (``confidence.crowding``)

    @property
    def verified(self) -> int:
        return len(self.pairs)

    @property
    def significance(self) -> float:
        return significance(self.interior, self.matches)

    @property
    def confident(self) -> bool:
        return is_confident(self.interior, self.matches, self.crowding)


@dataclass(frozen=True)
class Scored:
    """A re-ranked candidate: its fused score (verified matches + first-stage cosine)."""

    id: int
    score: float
    evidence: Evidence


def match_evidence(query: Features, candidate: Features, crowding: float = 1.0) -> Evidence:
    """The verified correspondences between two images' features, and how many mutual
    matches they were drawn from; ``crowding``: the query's (``confidence.crowding``)."""
    pairs = mutual_matches(query.descriptors, candidate.descriptors)
    in_query, in_candidate = query.keypoints[pairs[:, 0]], candidate.keypoints[pairs[:, 1]]
    keep = consistent_matches(in_query, in_candidate)
    interior = away_from_border(in_query[keep], query.image_size) & away_from_border(in_candidate[keep], candidate.image_size)
    return Evidence(pairs[keep], len(pairs), int(interior.sum()), crowding)


def verified_matches(query: Features, candidate: Features) -> np.ndarray:
    """K x 2 (query row, candidate row) correspondences that survive verification."""
    return match_evidence(query, candidate).pairs


def rerank(query: Features, shortlist: Sequence[tuple[int, float]], load: Callable[[int], Features],
           crowding: float = 1.0) -> list[Scored]:
    """The shortlist of (id, first-stage score) re-scored, best first; ``load`` gives a
    candidate's stored features (called in this thread; the matching runs on the cores'
    worker threads, ``threads.map_candidates``); ``crowding``: the query's."""
    found = map_candidates(partial(match_evidence, query, crowding=crowding), (load(image_id) for image_id, _ in shortlist))
    scored = [Scored(image_id, evidence.verified + score, evidence) for (image_id, score), evidence in zip(shortlist, found)]
    return sorted(scored, key=lambda item: -item.score)


__all__ = ["DEFAULT_SHORTLIST", "Evidence", "Scored", "match_evidence", "rerank", "verified_matches"]
