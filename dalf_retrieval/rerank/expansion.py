"""Query expansion from verified results only.

After re-ranking, the best results whose verified matches with the query reach
``MIN_VERIFIED`` are trusted: their first-stage vectors are added to the query's (average
query expansion), a second first-stage search shortlists as many new candidates (views
the query alone missed), and every candidate of both shortlists is scored by its evidence: its own verified matches with
the query, or, when more, ``TRANSITIVE_WEIGHT`` times the matches it shares through the
best trusted result (a strongly folded view can match a milder view of its object far
better than it matches the query). Unverified results never expand the query, so a wrong
first hit cannot drag in its own look-alikes. The cost is a second search and up to two
shortlists of matching.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from dalf_model import Features

from ..index.bovw import l2_normalise
from . import Evidence, Scored, match_evidence, verified_matches

MIN_VERIFIED = 20  # verified matches that make a result trusted
EXPANSION_IMAGES = 3  # trusted results (at most) added to the query vector
TRANSITIVE_WEIGHT = 0.5


def trusted(ranked: Sequence[Scored]) -> list[int]:
    """Ids of the re-ranked results trusted to expand the query."""
    return [s.id for s in ranked[:EXPANSION_IMAGES] if s.evidence.verified >= MIN_VERIFIED]


def expanded_vector(vector: np.ndarray, trusted_vectors: np.ndarray) -> np.ndarray:
    """The query's first-stage vector plus the trusted results', unit length (1 x dim)."""
    return l2_normalise(np.atleast_2d(vector).sum(0, keepdims=True) + trusted_vectors.sum(0, keepdims=True))


def rescore(
    query: Features,
    candidates: Sequence[tuple[int, float]],
    direct: dict[int, Evidence],
    anchor: int,
    load: Callable[[int], Features],
    crowding: float = 1.0,
) -> list[Scored]:
    """The (id, expanded-query score) ``candidates`` scored by their evidence, best first.
    ``direct`` holds what matching with the query (of this ``crowding``) found already (and
    gains the rest); ``anchor`` is the best trusted result."""
    anchor_features = load(anchor)
    scored = []
    for image_id, score in candidates:
        if image_id not in direct:
            direct[image_id] = match_evidence(query, load(image_id), crowding)
        weight = float(direct[image_id].verified)
        if image_id != anchor:
            through = min(direct[anchor].verified, len(verified_matches(anchor_features, load(image_id))))
            weight = max(weight, TRANSITIVE_WEIGHT * through)
        scored.append(Scored(image_id, weight + score, direct[image_id]))
    return sorted(scored, key=lambda item: -item.score)
