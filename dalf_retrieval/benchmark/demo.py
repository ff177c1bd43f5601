"""``dalf-retrieve demo``: the whole product on a small built-in dataset, in four steps that
each say what they do: render hard views (small deformed sheets in cluttered scenes, as
users' photos are), index the database images, query with views the index has never seen,
and benchmark DALF against SIFT."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

from dalf_model.weights import resolve_weights

from ..engine import IndexConfig, RetrievalEngine
from ..results import Progress
from .dataset import load_dataset
from .runner import MethodResult, run_benchmark
from .synth import DatasetSpec, make_dataset, real_folder

DEMO_SIZE = (512, 384)  # the demo's frames: the hard preset's small objects, at a size that indexes quickly
SHOWN_QUERIES = 3


def run_demo(
    folder: Path, objects: int, views: int, real: Path | None, weights: str | os.PathLike | None,
    say: Callable[[str], None], indexing: Callable[[], tuple[object, Progress]],
    progress_for: Callable[[str], Progress | None] | None = None,
) -> tuple[list[MethodResult], dict[str, Path]]:
    """Run the demo in ``folder`` (``dataset/``, ``index/``, ``benchmark/``, the first two
    made anew); ``say`` reports each step, ``indexing()`` gives a context and a progress
    callback for the indexing step. The benchmark's results and files."""
    weights = resolve_weights(weights)  # before any work: missing weights are the first thing to know
    data, index_dir, results_dir = folder / "dataset", folder / "index", folder / "benchmark"
    for old in (data, index_dir):
        shutil.rmtree(old, ignore_errors=True)
    say(f"1/4 rendering {objects} generated deformable objects x {views} hard views (cluttered scenes) -> {data}")
    counts = make_dataset(data, DatasetSpec(objects, views, max(2, objects // 2), DEMO_SIZE, 0, preset="hard"), real_folder(real))
    if counts["real_objects"]:
        say(f"    and {counts['real_objects']} real ones from the shared videos and photos: {counts['objects']} objects, "
            f"{counts['distractors']} distractors, {counts['images']} images")
    parsed = load_dataset(data)
    say(f"2/4 indexing the {len(parsed.database)} database images (queries left out) -> {index_dir}")
    with RetrievalEngine.create(index_dir, IndexConfig(), weights=weights) as engine:
        bar, update = indexing()
        with bar:
            engine.add([parsed.entries[k].path for k in parsed.database], root=data, progress=update)
        say("3/4 querying with views the index has never seen")
        for query in parsed.queries[:SHOWN_QUERIES]:
            hits = engine.query(parsed.entries[query].path, k=3, mask=parsed.entries[query].mask)
            marks = ", ".join(f"{h.path} {'✓' if h.label == parsed.labels[query] else '✗'} ({h.score:.2f})" for h in hits)
            say(f"    {query}: {marks}")
    say("4/4 benchmark, DALF vs SIFT")
    return run_benchmark(data, ["dalf", "sift"], results_dir, progress_for=progress_for, weights=weights)
