"""Where each miss is lost: for every relevant view left out of a query's top ``K_MAX``, the
stage of the engine's search that lost it, read from the query's ``QueryTrace``.

- **first stage**: no pass's first stage ranked it into the shortlist re-ranked (its best
  first-stage rank says how far out it was; None beyond the trace's depth);
- **verification**: re-ranked, but its verified matches did not lift it into the top (against
  the verified matches of the last hit shown);
- **expansion**, **links**, **second pass**: it was in the top after the stage before and
  that stage moved it out.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..results import QueryTrace

STAGES = ("first stage", "verification", "expansion", "links", "second pass")


@dataclass(frozen=True)
class Loss:
    """One relevant view missing from a query's top ``k``, and the stage that lost it."""

    query: str
    view: str
    stage: str  # one of STAGES
    first_stage_rank: int | None  # its best rank (1-based) over the passes' first stages; None: beyond the depth
    verified: int | None  # its verified matches, if re-ranked
    last_shown_verified: int | None  # the verified matches of the k-th hit (None: not re-ranked, or fewer hits)


def losses(query: str, trace: QueryTrace, relevant: set[str], k: int) -> list[Loss]:
    """The ``Loss`` of every view in ``relevant`` (database keys) missing from the top ``k``
    of the traced answer."""
    ids = {path: image_id for image_id, path in trace.paths.items()}
    answer = trace.stages[-1][1][:k] if trace.stages else []
    last_shown = trace.verified.get(answer[-1]) if len(answer) == k else None
    found = []
    for view in sorted(relevant):
        image_id = ids.get(view)
        if image_id is not None and image_id in answer:
            continue
        ranks = [ranking.index(image_id) + 1 for ranking in trace.first_stage if image_id in ranking]
        found.append(Loss(query, view, _stage(trace, image_id, k), min(ranks, default=None),
                          trace.verified.get(image_id), last_shown))
    return found


def _stage(trace: QueryTrace, image_id: int | None, k: int) -> str:
    """The stage that lost ``image_id``: the one after the last ranking whose top ``k`` held
    it, or, never held, "verification" if it was re-ranked and "first stage" if not."""
    held = [i for i, (_, ranking) in enumerate(trace.stages) if image_id in ranking[:k]]
    if held and held[-1] + 1 < len(trace.stages):
        return trace.stages[held[-1] + 1][0]
    return "verification" if image_id in trace.verified else "first stage"


def shortlisted(trace: QueryTrace, relevant: set[str], shortlist: int) -> int:
    """How many of ``relevant`` the first pass's first stage ranked within ``shortlist``
    (the candidates re-ranked): the first stage's recall, before anything can recover a view."""
    first = trace.first_stage[0][:shortlist] if trace.first_stage else []
    return sum(trace.paths.get(i) in relevant for i in first)


def summary(found: list[Loss], views: int) -> dict:
    """Counts per stage of ``found`` over ``views`` relevant views, with what describes each
    kind: the first-stage losses' median rank (and how many lay beyond the trace's depth),
    the verification losses' median verified matches against the last hit's."""
    counts = Counter(loss.stage for loss in found)
    out: dict = {"views": views, "missed": len(found), "by_stage": {stage: counts.get(stage, 0) for stage in STAGES}}
    ranks = [loss.first_stage_rank for loss in found if loss.stage == "first stage"]
    out["first_stage_median_rank"] = _median([r for r in ranks if r is not None])
    out["first_stage_beyond_depth"] = sum(r is None for r in ranks)
    checked = [loss for loss in found if loss.stage == "verification"]
    out["verification_median_verified"] = _median([loss.verified for loss in checked if loss.verified is not None])
    out["verification_median_last_shown"] = _median([loss.last_shown_verified for loss in checked if loss.last_shown_verified is not None])
    return out


def _median(values: list[int]) -> float | None:
    return float(np.median(values)) if values else None


def markdown(summaries: dict[str, dict], encoding: str, k: int, depth: int) -> str:
    """A table of the misses per stage, a column per method."""
    names = list(summaries)
    lines = [f"Where the relevant views left out of the top {k} were lost ({encoding}; the engine's trace of each query):", "",
             "| stage | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for stage in STAGES:
        lines.append(f"| {stage} | " + " | ".join(str(s["by_stage"][stage]) for s in summaries.values()) + " |")
    lines.append("| missed / relevant views | " + " | ".join(f"{s['missed']} / {s['views']}" for s in summaries.values()) + " |")
    lines.append("| first stage: median rank (beyond " + str(depth) + ") | "
                 + " | ".join(f"{_shown(s['first_stage_median_rank'])} ({s['first_stage_beyond_depth']})" for s in summaries.values()) + " |")
    lines.append("| verification: median verified / last hit's | "
                 + " | ".join(f"{_shown(s['verification_median_verified'])} / {_shown(s['verification_median_last_shown'])}"
                              for s in summaries.values()) + " |")
    return "\n".join(lines) + "\n"


def _shown(value: float | None) -> str:
    return "-" if value is None else f"{value:g}"
