"""Time queries on a collection of two shards (``dalf_retrieval.distributed.Collection``, a
local Ray instance) against the same queries on one index holding both halves, and Ray's
start-up. The data: a ``make-dataset`` dataset (default preset), its database split in halves
by object folder; its features extracted once and every index built from them. Each query
(an object's first view, with its mask) is timed end to end (extraction included) and after
extraction (``query_features`` / ``search_features``), one index and the collection
interleaved; whole photos (no mask, the second pass) end to end. The indexes are built once
per ``--dir``. Ray's actors run one thread each: ``OMP_NUM_THREADS=1`` gives this process one
too, for a like-for-like comparison on a loaded machine. Usage:
python tools/bench_shards.py [--objects 20] [--views 6] [--distractors 20] [--size 400x300]
[--method dalf] [--dir DIR]."""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from dalf_model.precisions import resolve_precision
from dalf_model.image_io import load_image
from dalf_retrieval.benchmark.dataset import load_dataset
from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset
from dalf_retrieval.distributed import Collection
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.methods import bounded_features, make_method


def timed(call) -> tuple[float, object]:
    start = time.perf_counter()
    result = call()
    return time.perf_counter() - start, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=20)
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--distractors", type=int, default=20)
    parser.add_argument("--size", default="400x300")
    parser.add_argument("--method", default="dalf")
    parser.add_argument("--dir", type=Path, default=None)
    args = parser.parse_args()
    work = args.dir or Path(tempfile.mkdtemp(prefix="bench_shards_"))
    width, height = map(int, args.size.split("x"))
    root = work / "dataset"
    if not root.exists():
        make_dataset(root, DatasetSpec(args.objects, args.views, args.distractors, (width, height), seed=0))
    data = load_dataset(root)
    config = IndexConfig(method=args.method, precision=resolve_precision("auto") if args.method == "dalf" else "float32")
    method = make_method(args.method, config.top_k, config.precision)
    labels = sorted({data.labels[k] for k in data.database})
    halves = [[k for k in data.database if data.labels[k] in set(labels[i::2])] for i in (0, 1)]
    directories = {name: work / name for name in ("one", "shard_a", "shard_b")}
    if not all(d.exists() for d in directories.values()):  # built once per --dir
        seconds, features = timed(lambda: {k: bounded_features(method, load_image(data.entries[k].path), data.entries[k].mask,
                                                               config.mask_margin, config.max_side, config.border_margin)
                                           for k in data.database})
        print(f"extraction {seconds / len(data.database):.3f} s an image")
        for name, keys in (("one", data.database), ("shard_a", halves[0]), ("shard_b", halves[1])):
            with RetrievalEngine.create(directories[name], config, method) as engine:
                engine.add_features([data.entries[k] for k in keys], {k: features[k] for k in keys}, data.root)
    print(f"{len(data.database)} database images ({len(halves[0])} and {len(halves[1])} in the shards), {len(data.queries)} queries, "
          f"{args.method} ({method.precision}), {torch.get_num_threads()} torch threads here")
    stamps = [("start", time.perf_counter())]
    collection = Collection([directories["shard_a"], directories["shard_b"]], feature_method=method,
                            progress=lambda what: stamps.append((what, time.perf_counter())))
    stamps.append(("ready", time.perf_counter()))
    phases = ", ".join(f"{stamps[i][0]} {stamps[i + 1][1] - stamps[i][1]:.2f} s" for i in range(1, len(stamps) - 1))
    print(f"collection open: {stamps[-1][1] - stamps[0][1]:.2f} s ({phases})")
    times: dict[str, list[float]] = {name: [] for name in ("one", "collection", "one_after", "collection_after", "one_whole", "collection_whole")}
    with RetrievalEngine.open(directories["one"], feature_method=method) as one, collection:
        paths = [data.entries[k].path for k in data.queries]
        one.query(paths[0]), collection.query(paths[0])  # warm
        for path in paths:
            times["one"].append(timed(lambda: one.query(path, k=20))[0])
            times["collection"].append(timed(lambda: collection.query(path, k=20))[0])
            query = one.query(path).features
            times["one_after"].append(timed(lambda: one.query(query))[0])
            times["collection_after"].append(timed(lambda: collection.query(query))[0])
            pixels = load_image(path)
            times["one_whole"].append(timed(lambda: one.query(pixels, k=20))[0])
            times["collection_whole"].append(timed(lambda: collection.query(pixels, k=20))[0])
    for what, single, sharded in (("masked, extraction included", "one", "collection"), ("after extraction", "one_after", "collection_after"),
                                  ("whole photos (second pass), extraction included", "one_whole", "collection_whole")):
        a, b = statistics.median(times[single]) * 1000, statistics.median(times[sharded]) * 1000
        print(f"{what}: one index {a:.1f} ms, two shards {b:.1f} ms (median of {len(times[single])}; +{b - a:.1f} ms)")


if __name__ == "__main__":
    main()
