"""Time reading a re-ranking shortlist's features: ``FeatureStore`` (features.sqlite) against
the per-image ``.npz`` files of index formats 1 and 2, on synthetic 1024-keypoint DALF-sized
features. Cold: the files evicted from the OS page cache (posix_fadvise) and a new store;
warm: the same reads again. Usage: python tools/bench_feature_reads.py [--entries 2000]
[--reads 100] [--rounds 5] [--dir DIR]."""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_retrieval.atomic import save_npz
from dalf_retrieval.index.features_store import FeatureStore


def npz_path(root: Path, sha256: str) -> Path:
    """Where the per-image layout kept an image's features (``features/<sha[:2]>/<sha>.npz``)."""
    return root / "features" / sha256[:2] / f"{sha256}.npz"


def evict(paths: list[Path]) -> None:
    """Drop ``paths`` from the OS page cache (their pages are clean once fsynced)."""
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def timed(read: Callable[[str], object], shas: list[str]) -> float:
    """Milliseconds to read every one of ``shas``."""
    start = time.perf_counter()
    for sha in shas:
        read(sha)
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--entries", type=int, default=2000)
    parser.add_argument("--reads", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--dir", type=Path, default=None, help="where to build the stores (default: a temporary folder)")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(dir=args.dir))
    try:
        run(root, args)
    finally:
        shutil.rmtree(root)


def run(root: Path, args: argparse.Namespace) -> None:
    rng = np.random.default_rng(0)
    shas = [f"{i:064x}" for i in range(args.entries)]
    store = FeatureStore(root)
    write_db = write_npz = 0.0
    for sha in shas:
        descriptors = rng.standard_normal((1024, 128)).astype(np.float32)
        features = Features((rng.random((1024, 2)) * 640).astype(np.float32), rng.standard_normal(1024).astype(np.float32),
                            descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True), (480, 640))
        start = time.perf_counter()
        store.save(sha, features)
        write_db += time.perf_counter() - start
        start = time.perf_counter()
        save_npz(npz_path(root, sha), keypoints=features.keypoints, scores=features.scores,
                 descriptors=features.descriptors.astype(np.float16))
        write_npz += time.perf_counter() - start
    store.close()
    npz_files = [npz_path(root, sha) for sha in shas]
    db_files = [p for p in root.iterdir() if p.name.startswith("features.sqlite")]
    print(f"{args.entries} entries of 1024 keypoints; write per entry: features.sqlite "
          f"{write_db / args.entries * 1e3:.2f} ms, npz {write_npz / args.entries * 1e3:.2f} ms; "
          f"sizes: features.sqlite {sum(p.stat().st_size for p in db_files) / 2**20:.0f} MiB, "
          f"npz {sum(p.stat().st_size for p in npz_files) / 2**20:.0f} MiB")

    def npz_read(sha: str) -> Features:  # what FeatureStore did before features.sqlite
        with np.load(npz_path(root, sha)) as stored:
            return Features(stored["keypoints"], stored["scores"], stored["descriptors"].astype(np.float32), (480, 640))

    results: dict[str, dict[str, list[float]]] = {"features.sqlite": {"cold": [], "warm": []}, "npz files": {"cold": [], "warm": []}}
    for _ in range(args.rounds):
        shortlist = [str(sha) for sha in rng.choice(shas, args.reads, replace=False)]
        reader = FeatureStore(root, read_only=True)
        for name, read in (("features.sqlite", lambda sha: reader.load(sha, (480, 640))), ("npz files", npz_read)):
            evict(db_files + npz_files)
            results[name]["cold"].append(timed(read, shortlist))
            results[name]["warm"].append(timed(read, shortlist))
        reader.close()
    for name, runs in results.items():
        print(f"{name:16s}" + "".join(f"  {kind} {statistics.median(times):6.1f} ms" for kind, times in runs.items())
              + f"  (median of {args.rounds} rounds of {args.reads} reads)")


if __name__ == "__main__":
    main()
