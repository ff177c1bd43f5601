"""Merging the shards' hits into one ranking, by a score that means the same in every shard.

Each shard ranks its own images by the engine's fused score (``Hit.score``): the verified
local matches with the query (or, for a view linked to a confident hit, what it shares with
the query through that view) plus the first-stage cosine, which only breaks ties since it
is below 1. The verified count depends only on the query's features and the image's
stored ones, so it is the same whichever shard holds the image (shards storing compact
features each have their own codec, so there it is the same up to their quantisation):
merged by this score, the collection ranks images as one index holding them all would,
wherever verified counts differ. Only the cosine is the shard's own (its vocabulary and idf are trained on its images
alone), so images with the same verified count may come in another order than one index
would give, and hits past every shard's re-ranked shortlist (scored by the cosine alone)
compare across shards only roughly. ``significance`` and ``confident`` (the calibrated
score: ``rerank.confidence``) are properties of the pair too and are kept as the shard reports them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from ..results import Hit


def _verified(hit: Hit) -> int:
    return -1 if hit.verified is None else hit.verified


def better_of_passes(first: Sequence[Hit], second: Sequence[Hit]) -> list[Hit]:
    """One shard's hits of a whole photo's two passes merged per image as the engine merges
    them (``Search.refined``): the better score, and the verified matches (count,
    significance, confident) of the pass that verified more (the first on a tie); best first."""
    merged = {hit.id: hit for hit in first}
    for hit in second:
        had = merged.get(hit.id)
        if had is None:
            merged[hit.id] = hit
            continue
        seen = hit if _verified(hit) > _verified(had) else had
        merged[hit.id] = replace(had, score=max(had.score, hit.score), verified=seen.verified,
                                 significance=seen.significance, confident=seen.confident)
    return sorted(merged.values(), key=lambda hit: -hit.score)


def merged(answers: Sequence[tuple[str, Sequence[Hit]]], k: int) -> list[Hit]:
    """The ``k`` best of the shards' hits, by fused score (the shard's order, then the
    shard's position in the collection, on equal scores); ``answers``: (shard directory,
    its hits best first) by position, None for a shard that did not answer."""
    pool = [(-hit.score, index, rank, hit, directory)
            for index, (directory, hits) in enumerate(answers) if hits is not None
            for rank, hit in enumerate(hits)]
    pool.sort(key=lambda entry: entry[:3])
    return [replace(hit, rank=rank, shard=directory) for rank, (_, _, _, hit, directory) in enumerate(pool[:k], 1)]
