"""Retrieval benchmarks: indexing overhead over extraction, and query latency (warm
through the API, cold through the CLI, with and without re-ranking at 10,000 images).
Search at 10^5-10^7 images is ``scale``'s.

Run as ``dalf-retrieve bench-retrieval`` or ``python -m dalf_retrieval.benchmark.speed``.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dalf_model import Features
from dalf_model.image_io import load_image

from ..engine import IndexConfig, RetrievalEngine
from ..methods import DALFMethod, FeatureMethod
from ..rerank import DEFAULT_SHORTLIST
from ..samples import make_sample_collection
from ..scan import entry_for


class TimedMethod:
    """Wraps a feature method and adds up the seconds spent inside ``extract``."""

    def __init__(self, method: FeatureMethod) -> None:
        self.inner, self.seconds = method, 0.0

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def extract(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.inner.extract(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start


@dataclass(frozen=True)
class IndexingFigures:
    images: int
    extraction_seconds: float  # time inside the method's extract during the indexing run
    indexing_seconds: float  # index_folder end to end, model already loaded
    overhead: float  # (indexing - extraction) / extraction: decoding, hashing, K-Means, writes
    warm_query_ms: float  # RetrievalEngine.query (re-ranking, the default), model loaded
    plain_query_ms: float  # the same with rerank=0 (the first stage alone)
    cli_query_seconds: float  # 'dalf-retrieve query' as a new process, model load included


def bench_indexing(
    objects_per_photo: int = 4, views: int = 4, size: tuple[int, int] = (640, 480), repeats: int = 5,
    weights: str | Path | None = None,
) -> IndexingFigures:
    """Index a generated collection and compare with extraction alone (DALF from the
    checkpoint ``weights``; default: resolved as ``load_dalf`` does)."""
    method = TimedMethod(DALFMethod(weights=weights))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "db"
        paths = make_sample_collection(root, objects_per_photo, views, size)
        method.inner.extract(load_image(paths[0]), None)  # warm-up: oneDNN picks its kernels
        start = time.perf_counter()
        engine = RetrievalEngine.create(Path(tmp) / "idx", IndexConfig(), method)
        engine.index_folder(root)
        indexing = time.perf_counter() - start
        extraction = method.seconds
        query = paths[1]
        engine.query(query)
        warm, plain = [], []
        for _ in range(repeats):  # interleaved, so both modes see the same machine
            for rerank, times in ((DEFAULT_SHORTLIST, warm), (0, plain)):
                start = time.perf_counter()
                engine.query(query, k=20, rerank=rerank)
                times.append(time.perf_counter() - start)
        engine.close()
        command = [sys.executable, "-m", "dalf_retrieval", "query", str(query), "--index-dir", str(Path(tmp) / "idx")]
        command += [] if weights is None else ["--weights", str(weights)]
        cold = []
        for _ in range(3):
            start = time.perf_counter()
            subprocess.run(command, check=True, capture_output=True)
            cold.append(time.perf_counter() - start)
    return IndexingFigures(
        len(paths), extraction, indexing, (indexing - extraction) / extraction,
        1000 * statistics.median(warm), 1000 * statistics.median(plain), statistics.median(cold),
    )


@dataclass(frozen=True)
class RerankScaleFigures:
    images: int
    keypoints: float  # mean stored keypoints per image
    build_seconds: float  # add_features in batches (vocabulary, vectors included), features given
    plain_ms: list[float]  # warm query, first stage alone, extraction included
    reranked_ms: list[float]  # the same query re-ranking DEFAULT_SHORTLIST candidates
    plain_found: int  # of the query's SCALE_VIEWS views, how many the plain top SCALE_VIEWS holds
    reranked_found: int  # the same, re-ranked


SCALE_BATCH = 1000  # images added per add_features call by bench_rerank_at_scale
SCALE_VIEWS = 8  # images per synthetic object


def jittered(features: Features, rng: np.random.Generator) -> Features:
    """Another view's worth of features near ``features``: descriptors moved by noise
    (and re-normalised), keypoints by about a pixel."""
    descriptors = features.descriptors + rng.normal(0, 0.02, features.descriptors.shape).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    keypoints = features.keypoints + rng.normal(0, 1.0, features.keypoints.shape).astype(np.float32)
    return Features(keypoints, features.scores, descriptors, features.image_size)


def disguised(features: Features, rng: np.random.Generator) -> Features:
    """A different object with the same statistics: descriptors under a random rotation of
    descriptor space, keypoints dealt to other descriptors."""
    rotation, _ = np.linalg.qr(rng.normal(size=(features.descriptors.shape[1],) * 2))
    descriptors = (features.descriptors @ rotation.astype(np.float32)).astype(np.float32)
    keypoints = features.keypoints[rng.permutation(len(features))]
    return Features(keypoints, features.scores, descriptors, features.image_size)


def bench_rerank_at_scale(
    images: int = 10_000, repeats: int = 7, progress: Callable[[int, int, str], None] | None = None,
    weights: str | Path | None = None, size: tuple[int, int] = (640, 480),
) -> RerankScaleFigures:
    """A warm query with and without re-ranking over an index of ``images`` images, built
    by the engine from the DALF features of 16 generated views (``size``: width, height): objects of
    ``SCALE_VIEWS`` jittered copies each, the first one per real view, the rest disguised
    (``disguised``) so that a query's shortlist holds its own views and unrelated ones, as
    in a real collection. Each synthetic image gets a small file (the engine hashes files).
    ``weights``: the DALF checkpoint, as for ``bench_indexing``."""
    method = DALFMethod(weights=weights)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        views = make_sample_collection(Path(tmp) / "views", 4, 4, size)
        real = [method.extract(load_image(path), None) for path in views]
        root = Path(tmp) / "db"
        engine = RetrievalEngine.create(Path(tmp) / "idx", IndexConfig(search="exact"), method)
        build, base = 0.0, real[0]
        for first in range(0, images, SCALE_BATCH):  # in batches: 10,000 images' features are 4 GB
            entries, given = [], {}
            for i in range(first, min(first + SCALE_BATCH, images)):
                obj = i // SCALE_VIEWS
                if i % SCALE_VIEWS == 0:
                    base = real[obj] if obj < len(real) else disguised(real[obj % len(real)], rng)
                folder = root / f"object_{obj:05d}"
                folder.mkdir(parents=True, exist_ok=True)
                path = folder / f"view_{i % SCALE_VIEWS}.png"
                cv2.imwrite(str(path), np.frombuffer(i.to_bytes(4, "little"), np.uint8).reshape(1, 4))
                entry = entry_for(path, root)
                entries.append(entry)
                given[entry.key] = jittered(base, rng)
            start = time.perf_counter()
            engine.add_features(entries, given, root)
            build += time.perf_counter() - start
            if progress:
                progress(first + len(entries), images, entries[-1].key)
        query = views[1]
        engine.query(query)  # warm: vectors loaded, kernels chosen
        plain, reranked, found = [], [], {}
        for _ in range(repeats):  # interleaved, so both see the same machine
            for rerank, times in ((0, plain), (DEFAULT_SHORTLIST, reranked)):
                start = time.perf_counter()
                hits = engine.query(query, k=SCALE_VIEWS, rerank=rerank)
                times.append(1000 * (time.perf_counter() - start))
                found[rerank > 0] = sum(hit.label == "object_00001" for hit in hits)  # views[1]'s object
        engine.close()
    keypoints = float(np.mean([len(f) for f in real]))
    return RerankScaleFigures(images, keypoints, build, plain, reranked, found[False], found[True])


def format_report(indexing: IndexingFigures | None, scale: RerankScaleFigures | None = None) -> str:
    lines: list[str] = []
    if indexing is not None:
        i = indexing
        lines += [
            f"indexing {i.images} images of 640x480 (vocabulary, histograms, writes included)",
            f"inside extraction {i.extraction_seconds:.1f} s, index end to end {i.indexing_seconds:.1f} s, "
            f"overhead {i.overhead:.1%} (decoding, hashing, K-Means, histograms, writes)",
            f"query: warm API {i.warm_query_ms:.0f} ms (median, re-ranking {min(DEFAULT_SHORTLIST, i.images)} candidates) vs "
            f"{i.plain_query_ms:.0f} ms without ({i.warm_query_ms / i.plain_query_ms:.2f}x, extraction included), "
            f"CLI end to end {i.cli_query_seconds:.2f} s (model load included)",
        ]
    if scale is not None:
        plain, reranked = statistics.median(scale.plain_ms), statistics.median(scale.reranked_ms)
        lines += [
            "",
            f"re-ranking at scale: {scale.images} images ({scale.keypoints:.0f} keypoints each; objects of {SCALE_VIEWS} "
            f"jittered copies of 640x480 views' features), index built in {scale.build_seconds:.0f} s",
            f"warm query, extraction included: plain {plain:.0f} ms (p95 {np.percentile(scale.plain_ms, 95):.0f}), "
            f"re-ranking {DEFAULT_SHORTLIST} candidates {reranked:.0f} ms (p95 {np.percentile(scale.reranked_ms, 95):.0f}): "
            f"{reranked / plain:.2f}x; the query's {SCALE_VIEWS} views in its top {SCALE_VIEWS}: "
            f"{scale.plain_found} plain, {scale.reranked_found} re-ranked",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_report(bench_indexing()))
