"""Verified links between indexed images, made at index time, and how a query follows them.

Each new image is matched, as a query would match it, against its ``IndexConfig.links``
best first-stage candidates among the indexed images; those it matches confidently become
its links, stored both ways (so older images gain links to newer ones, and an update costs
the new images alone). A query that confidently finds one view of an object then reaches the
views linked to it, even those it matches poorly itself (a strong fold, a steep tilt, a small
object in a whole photo): such a view scores ``TRANSITIVE_WEIGHT`` times the matches it
shares with the query through the view found (the smaller of the two counts), as query
expansion scores them, without expansion's second search and matching at query time. A
view's ``confident`` flag still says what its own matches with the query say.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

from dalf_model import Features

from ..config import DEFAULT_LINK_CANDIDATES  # noqa: F401  (re-exported)
from ..threads import map_candidates
from . import Scored, match_evidence
from .expansion import TRANSITIVE_WEIGHT

LINK_ANCHORS = 5  # the best re-ranked hits, when confident, whose links a query follows

Link = tuple[int, int]  # (other image id, verified matches)


def confident_links(features: Features, candidates: Sequence[int], load: Callable[[int], Features]) -> list[Link]:
    """The ``candidates`` (ids) whose stored features (``load``, called in this thread) match
    ``features`` confidently; matched on the cores' worker threads (``threads``)."""
    found = map_candidates(partial(match_evidence, features), (load(image_id) for image_id in candidates))
    return [(image_id, evidence.verified) for image_id, evidence in zip(candidates, found) if evidence.confident]


def anchors(head: Sequence[Scored]) -> list[Scored]:
    """The re-ranked hits whose links a query follows: the confident ones among the first."""
    return [s for s in head[:LINK_ANCHORS] if s.evidence.confident]


def through_scores(anchored: Sequence[Scored], links: dict[int, list[Link]]) -> dict[int, float]:
    """Image id -> the best score it reaches through an anchor it is linked to."""
    scores: dict[int, float] = {}
    for anchor in anchored:
        for other, verified in links.get(anchor.id, []):
            score = TRANSITIVE_WEIGHT * min(anchor.evidence.verified, verified)
            if score > scores.get(other, 0.0):
                scores[other] = score
    return scores
