"""What today's defaults cost against the previous ones, measured side by side in one run:
indexing time per image and warm query latency (``dalf-retrieve bench-defaults``).

The previous default kept border keypoints, made no links between indexed views and queried
whole photos in one pass; today's drops keypoints within ``DEFAULT_BORDER_MARGIN`` of the
border, links each new image to the views it matches confidently (``rerank.links``: the
verification runs at indexing) and gives a whole-photo query its second pass (the region of a
confident best hit, else the photo enlarged: ``rerank.region``) and shortlists it by its
regions too (``index.regions``); the side "no regions" is today's index queried without them,
what the defaults were before them. Both indexes are built from the same images with one
loaded model, alternating image by image, and every query runs through every side,
alternating, so that load on the machine falls on all alike.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dalf_model.image_io import load_image

from ..engine import IndexConfig, RetrievalEngine
from ..methods import make_method
from .dataset import load_dataset

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class Side:
    name: str
    index_seconds: list[float]  # per image, extraction included
    query_ms: list[float]  # per query, warm, extraction included
    confident_first: int  # queries whose first hit is confident
    links: int  # links between the indexed views


def _summary(values: list[float]) -> tuple[float, float]:
    return float(np.median(values)), float(np.percentile(values, 95))


def bench_defaults(
    root: str | Path, images: int = 100, queries: int = 12, weights: str | Path | None = None,
    progress: Progress | None = None,
) -> list[Side]:
    """Index ``images`` database images of the dataset at ``root`` twice (previous and
    today's defaults), the other views of the first ``queries`` queries first, and query
    both with those whole query photos."""
    dataset = load_dataset(root)
    asked = dataset.queries[:queries]
    relevant = [key for query in asked for key in dataset.relevant(query)]  # so that the second pass has work
    chosen = set(relevant)
    others = [key for key in dataset.database if key not in chosen]
    database = (relevant + others)[:images]
    method = make_method("dalf", IndexConfig.top_k, "float32", weights)
    configs = {"previous": IndexConfig(precision="float32", border_margin=0, links=0),
               "today": IndexConfig(precision="float32")}
    sides = {"previous": ("previous", {"refine": False, "regions": False}), "no regions": ("today", {"regions": False}),
             "today": ("today", {})}  # side -> (index, query settings)
    index_seconds = {name: [] for name in configs}
    query_ms = {name: [] for name in sides}
    confident = dict.fromkeys(sides, 0)
    total, done = 2 * len(database) + len(sides) * len(asked), 0
    with tempfile.TemporaryDirectory(prefix="dalf-bench-defaults-") as work:
        engines = {name: RetrievalEngine.create(Path(work) / name, config, method) for name, config in configs.items()}
        try:
            for key in database:
                for name, engine in engines.items():
                    start = time.perf_counter()
                    engine.add([dataset.entries[key].path], root=dataset.root)
                    index_seconds[name].append(time.perf_counter() - start)
                    done += 1
                    if progress:
                        progress(done, total, f"{name}: {key}")
            for name, engine in engines.items():
                engine.rebuild_vocabulary()  # both at the size their images support, as after a full run
            for turn, key in enumerate(asked):
                pixels = load_image(dataset.entries[key].path)
                order = list(sides) if turn % 2 == 0 else list(reversed(sides))
                for name in order:
                    index, settings = sides[name]
                    start = time.perf_counter()
                    hits = engines[index].query(pixels, **settings)
                    query_ms[name].append(1000 * (time.perf_counter() - start))
                    confident[name] += bool(hits and hits[0].confident)
                    done += 1
                    if progress:
                        progress(done, total, f"{name}: {key}")
            links = {name: engine.summary()["link_pairs"] for name, engine in engines.items()}
        finally:
            for engine in engines.values():
                engine.close()
    return [Side(name, index_seconds[index], query_ms[name], confident[name], links[index]) for name, (index, _) in sides.items()]


def format_report(sides: list[Side]) -> str:
    previous, before_regions, today = sides
    lines = [f"{'':<10} {'index s/image (median / p95)':>30} {'query ms (median / p95)':>26} {'confident first hits':>22} {'links':>7}"]
    for side in sides:
        index = _summary(side.index_seconds)
        query = _summary(side.query_ms)
        lines.append(f"{side.name:<10} {index[0]:>15.3f} / {index[1]:<12.3f} {query[0]:>11.0f} / {query[1]:<12.0f} "
                     f"{side.confident_first:>10} of {len(side.query_ms):<8} {side.links:>7}")
    index, query = (_summary(today.index_seconds), _summary(previous.index_seconds)), (_summary(today.query_ms), _summary(previous.query_ms))
    lines.append(
        f"ratio today / previous: indexing {index[0][0] / index[1][0]:.2f}x, query {query[0][0] / query[1][0]:.2f}x (medians); "
        f"p95: indexing {index[0][1] / index[1][1]:.2f}x, query {query[0][1] / query[1][1]:.2f}x"
    )
    regions, plain = _summary(today.query_ms), _summary(before_regions.query_ms)
    lines.append(f"ratio today / no regions: query {regions[0] / plain[0]:.2f}x (medians); p95 {regions[1] / plain[1]:.2f}x")
    return "\n".join(lines)
