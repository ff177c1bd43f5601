"""Retrieval benchmarks: search alone over synthetic histograms, indexing overhead over
extraction, and query latency (warm through the API, cold through the CLI).

Run as ``dalf-retrieve bench-retrieval`` or ``python -m dalf_retrieval.benchmark.speed``.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dalf_model.image_io import load_image

from ..bovw import encode, inverse_document_frequency
from ..engine import IndexConfig, RetrievalEngine
from ..methods import DALFMethod, FeatureMethod
from ..rerank import DEFAULT_SHORTLIST
from ..samples import make_sample_collection
from ..vector_index import VectorIndex


@dataclass(frozen=True)
class SearchFigures:
    kind: str
    images: int
    build_seconds: float
    median_ms: float
    views_found: float  # share of an object's other views found in the top 10


def synthetic_histograms(objects: int, views: int, words: int, keypoints: int, seed: int = 0) -> np.ndarray:
    """Word counts for ``objects`` x ``views`` images: views of one object share 60% of
    their word distribution, like views of one real object do."""
    rng = np.random.default_rng(seed)
    base = rng.dirichlet(np.full(words, 0.3), size=objects)
    mixture = 0.6 * np.repeat(base, views, axis=0) + 0.4 * rng.dirichlet(np.full(words, 0.3), size=objects * views)
    return np.stack([rng.multinomial(keypoints, p) for p in mixture]).astype(np.uint32)


def bench_search(images: int = 100_000, words: int = 300, queries: int = 200, views: int = 5) -> list[SearchFigures]:
    """Median single-query search time, exact and HNSW, over ``images`` tf-idf vectors."""
    counts = synthetic_histograms(images // views, views, words, 800)
    vectors = encode(counts, "tfidf", inverse_document_frequency(counts))
    ids = np.arange(len(vectors), dtype=np.int64)
    picks = np.random.default_rng(1).choice(len(vectors), queries, replace=False)
    results = []
    for kind in ("exact", "hnsw"):
        start = time.perf_counter()
        index = VectorIndex.build(ids, vectors, kind)
        build = time.perf_counter() - start
        times, found = [], []
        for q in picks:
            start = time.perf_counter()
            _, top = index.search(vectors[q], 11)
            times.append(time.perf_counter() - start)
            first = q // views * views
            others = [j for j in range(first, first + views) if j != q]
            found.append(np.isin(others, top).mean())
        results.append(SearchFigures(kind, len(vectors), build, 1000 * statistics.median(times), float(np.mean(found))))
    return results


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


def bench_indexing(objects_per_photo: int = 4, views: int = 4, size: tuple[int, int] = (640, 480), repeats: int = 5) -> IndexingFigures:
    """Index a generated collection and compare with extraction alone."""
    method = TimedMethod(DALFMethod())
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
        cold = []
        for _ in range(3):
            start = time.perf_counter()
            subprocess.run(command, check=True, capture_output=True)
            cold.append(time.perf_counter() - start)
    return IndexingFigures(
        len(paths), extraction, indexing, (indexing - extraction) / extraction,
        1000 * statistics.median(warm), 1000 * statistics.median(plain), statistics.median(cold),
    )


def format_report(search: list[SearchFigures], indexing: IndexingFigures | None) -> str:
    lines = ["search alone (synthetic tf-idf histograms, 300 words, one query at a time)"]
    lines.append(f"{'kind':<6} {'images':>8} {'build s':>8} {'median ms':>10} {'views found':>12}")
    for s in search:
        lines.append(f"{s.kind:<6} {s.images:>8} {s.build_seconds:>8.1f} {s.median_ms:>10.3f} {s.views_found:>11.1%}")
    if len(search) == 2:
        lines.append(f"hnsw is {search[0].median_ms / search[1].median_ms:.1f}x faster than exact")
    if indexing is not None:
        i = indexing
        lines += [
            "",
            f"indexing {i.images} images of 640x480 (vocabulary, histograms, writes included)",
            f"inside extraction {i.extraction_seconds:.1f} s, index end to end {i.indexing_seconds:.1f} s, "
            f"overhead {i.overhead:.1%} (decoding, hashing, K-Means, histograms, writes)",
            f"query: warm API {i.warm_query_ms:.0f} ms (median, re-ranking {min(DEFAULT_SHORTLIST, i.images)} candidates) vs "
            f"{i.plain_query_ms:.0f} ms without ({i.warm_query_ms / i.plain_query_ms:.2f}x, extraction included), "
            f"CLI end to end {i.cli_query_seconds:.2f} s (model load included)",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_report(bench_search(), bench_indexing()))
