"""Which relevant views a ranking misses, by what the view shows (the hard preset's
``views.json``): small in the frame, tilted, folded, occluded, blurred, dim."""

from __future__ import annotations

import json
from collections.abc import Callable

from .dataset import Dataset
from .hard import VIEWS_FILE
from .metrics import K_MAX

# (name, test on a view's drawn properties)
PROPERTIES: tuple[tuple[str, Callable[[dict], bool]], ...] = (
    ("covers under 10% of the frame", lambda v: v["coverage"] < 0.10),
    ("covers 10-15%", lambda v: 0.10 <= v["coverage"] < 0.15),
    ("covers 15% or more", lambda v: v["coverage"] >= 0.15),
    ("tilt 45 degrees or more", lambda v: v["tilt_degrees"] >= 45),
    ("folded, back face visible", lambda v: v["folded"]),
    ("partly occluded", lambda v: v["occluded"] > 0),
    ("motion blur", lambda v: v["motion_blur"] > 0),
    ("dim light", lambda v: v["dim"]),
)


def missed_by_property(dataset: Dataset, rankings: dict[str, list[str]]) -> list[tuple[str, int, int]] | None:
    """(property, relevant views missed from the top ``K_MAX``, relevant views) over every
    query, or None when the dataset has no ``views.json``."""
    listing = dataset.root / VIEWS_FILE
    if not listing.is_file():
        return None
    drawn = json.loads(listing.read_text())
    rows = []
    for name, test in PROPERTIES:
        missed = total = 0
        for query, ranking in rankings.items():
            top = set(ranking[:K_MAX])
            for view in dataset.relevant(query):
                if view in drawn and test(drawn[view]):
                    total += 1
                    missed += view not in top
        rows.append((name, missed, total))
    return rows


def markdown(by_method: dict[str, list[tuple[str, int, int]]], encoding: str) -> str:
    """A table of missed / relevant views per property, a column per method."""
    names = list(by_method)
    lines = [f"Relevant views left out of the top {K_MAX} ({encoding}), by what the view shows (missed / views):", "",
             "| view | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for i, (prop, _, _) in enumerate(next(iter(by_method.values()))):
        lines.append(f"| {prop} | " + " | ".join(f"{by_method[n][i][1]} / {by_method[n][i][2]}" for n in names) + " |")
    return "\n".join(lines) + "\n"
