"""Which object a photo shows: a query's hits grouped by object, each object ranked by the
evidence of its views together.

An object is a label (the folder its views are indexed under). Its score adds up the
significance (``rerank.confidence``: -log10 of the chance that unrelated images reach so many
verified matches) of its best ``OBJECT_VIEWS`` views: independent views that each verify the
query multiply their improbabilities, so an object two views confirm moderately outranks one
image that verified by chance; hits that were not re-ranked add their first-stage score
instead, far below any verified view's. An object is ``confident`` when its best view is
among the query's leading confident hits (those ranked above the first hit that is not
confident): the hits' flag is calibrated (its line is where unrelated images stop) and the
sum is not, so the sum orders objects but never makes one confident, and a chance confident
view ranked below a weak first hit does not make its object confident either (measured: on
the hard preset's seed 1 such a view made a wrong object confident; on the tuning seed the
rule costs no confident right object).

An image directly under the collection's root has no folder: unless told otherwise it is an
object of its own. Given the collection's groups of linked views (``grouping``), it takes
the object of its group instead, so a collection without labels still answers with objects.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from .results import Hit

OBJECT_VIEWS = 3  # views whose significances an object's score adds up
IDENTIFY_HITS = 50  # hits a query gathers before they are grouped into objects (every interface's identify)


@dataclass(frozen=True)
class ObjectMatch:
    """One object of a query's answer: its label, score, whether it is confident, and its
    views among the hits, best first."""

    label: str
    score: float
    confident: bool | None  # its best view among the leading confident hits (None: not re-ranked, no evidence either way)
    views: list[Hit]

    def as_json(self) -> dict:
        """The object as every interface shows it (``identify --json``, the HTTP API)."""
        return {"label": self.label, "score": round(self.score, 3), "confident": self.confident,
                "views": [h.as_json() for h in self.views]}


def view_evidence(hit: Hit) -> float:
    """What one view adds to its object's score: its significance when re-ranked, else its
    first-stage score (a cosine, at most 1: below any verified view's significance)."""
    return hit.significance if hit.significance is not None else hit.score


def unlabelled(hits: Sequence[Hit]) -> bool:
    """Whether a hit is an image directly under its collection's root (no folder: no label)."""
    return any("/" not in hit.path for hit in hits)


def objects(hits: Sequence[Hit], unlabelled_objects: Callable[[], Mapping[int, str]] | None = None) -> list[ObjectMatch]:
    """The hits' objects, best first (ties: the object with the better first view).
    ``unlabelled_objects`` gives the object of each grouped image without a folder
    (``grouping.unlabelled_objects``); it is called only when such an image is among the hits."""
    names = unlabelled_objects() if unlabelled_objects is not None and unlabelled(hits) else {}
    views: dict[str, list[Hit]] = {}
    for hit in hits:
        views.setdefault(names.get(hit.id, hit.label), []).append(hit)
    leading = next((n for n, h in enumerate(hits) if not h.confident), len(hits))  # hits ranked before the first not confident
    position = {id(h): n for n, h in enumerate(hits)}
    found = []
    for label, its in views.items():
        evidence = sorted((view_evidence(h) for h in its), reverse=True)[:OBJECT_VIEWS]
        confident = None if its[0].confident is None else position[id(its[0])] < leading
        found.append(ObjectMatch(label, float(sum(evidence)), confident, its))
    first_rank = {label: its[0].rank for label, its in views.items()}
    return sorted(found, key=lambda o: (-o.score, first_rank[o.label]))
