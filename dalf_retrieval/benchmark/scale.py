"""The engine at 10^5-10^7 images: build, incremental add and remove, search latency,
recall against exact search, memory and disk, all through the engine's own code.

No machine here extracts a million images, so the collection is synthetic, made to behave
like BoW histograms of real photographs: each image's keypoints fall 40% on words of its
own object (shared by its ``VIEWS`` views) and 60% on a few "textures" (topics of 100
words drawn with Zipf-like popularity) that unrelated images share too, 1,000 keypoints,
~500 distinct words of 2,000. The bulk is inserted as histograms (features of a million
images would be 270 GB); the images added afterwards come with synthetic features (each
descriptor a vocabulary word plus noise), so adding them runs the whole engine path:
hashing, quantising, storing features and rows, updating the vectors.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from dalf_model import Features

from ..engine import IndexConfig, RetrievalEngine
from ..index.bovw import encode
from ..index.store import encode_words, now
from ..scan import ImageEntry
from .rerank_data import RerankData

VIEWS = 5
FOLDERS = 100  # the bulk's keys are spread over this many folders: a filter by one keeps 1% of the collection
KEYPOINTS = 1000
BULK_BATCH = 5000
ADD_BATCH = 500  # images per add_features call while adding 1%
QUERIES = 200
RECALL_AT = 100
BOOTSTRAP = 60  # images the vocabulary and the codec are trained on (``index.compaction`` waits for 50,000 descriptors)
RERANK_K, RERANK_SHORTLIST = 20, 100  # the accurate mode's query: 20 hits, 100 candidates re-ranked
Progress = Callable[[str], None]


@dataclass(frozen=True)
class ScaleFigures:
    images: int
    kind: str  # the search structure auto picked
    build_s: float  # full rebuild of the vectors from the stored histograms (idf, training, encoding)
    add_1pct_s: float  # add_features of 1% more images, features given (quantising, storing, vectors)
    add_1pct_vectors_s: float  # of which the vector update (log replay, checkpoint)
    remove_100_s: float
    query_p50_ms: float  # the search stage, k=100: encoded query -> FAISS -> rows -> exact re-scoring
    query_p95_ms: float
    query_features_p50_ms: float  # the whole query_features (k=100, no re-ranking): quantising included
    recall_at_100: float  # of the exact top 100 (brute force over every vector, same idf)
    index_one_image_s: float  # 'dalf-retrieve index' of a folder with one new image, as a new process
    rss_bytes: int  # peak resident memory of a fresh process that opens the index and queries it
    disk_bytes_per_image: int  # database and vectors, per image
    feature_bytes_per_image: int  # features.sqlite per image that has stored features
    # the accurate mode (``rerank``: re-ranking data stored for every image), else None
    rerank_bytes_per_image: int | None = None  # what the index stores per image for re-ranking (compact blobs)
    query_rerank_p50_ms: float | None = None  # query_features, k=20, re-ranking 100 candidates (extraction excluded)
    query_rerank_p95_ms: float | None = None
    rerank_rss_bytes: int | None = None  # peak resident memory of a fresh process that opens the index and re-ranks a query
    # a filter keeping 1% of the images (one folder of the bulk's keys: ``QueryConfig.under``)
    filtered_p50_ms: float | None = None  # query_features, k=100, filtered (the filter's ids read once, as a service reads them)
    filtered_p95_ms: float | None = None
    query_features_p95_ms: float | None = None  # the unfiltered query_features, to compare with
    filter_ids_ms: float | None = None  # reading a filter's ids from the database (median over folders, uncached)
    filtered_recall_at_100: float | None = None  # of the exact filtered top 100 (brute force over the kept images)


class Collection:
    """The synthetic collection: word ids per image, a deterministic function of its number."""

    def __init__(self, words: int, seed: int = 0, topics: int = 500, topic_words: int = 100, own_words: int = 600) -> None:
        rng = np.random.default_rng(seed)
        popularity = np.minimum(rng.zipf(1.3, size=words).astype(float), 200)
        self.topics = rng.choice(words, size=(topics, topic_words), p=popularity / popularity.sum())
        self.table = rng.integers(0, words, 1 << 20)
        self.topic_table = rng.integers(0, topics, 1 << 20)
        self.words, self.own_words, self.seed = words, own_words, seed

    def word_ids(self, images: np.ndarray, seed: int) -> np.ndarray:
        """(len(images) x KEYPOINTS) word ids of the given image numbers (``seed``: which
        draw of their views)."""
        rng = np.random.default_rng([self.seed, seed, int(images[0]) if len(images) else 0])
        slot = ((images // VIEWS) * 2654435761) % len(self.table)
        m = len(images)
        own = self.table[(slot[:, None] + rng.integers(0, self.own_words, (m, KEYPOINTS))) % len(self.table)]
        topic = self.topic_table[(slot[:, None] + rng.integers(0, 6, (m, KEYPOINTS))) % len(self.topic_table)]
        textured = self.topics[topic, rng.integers(0, self.topics.shape[1], (m, KEYPOINTS))]
        return np.where(rng.random((m, KEYPOINTS)) < 0.4, own, textured)

    def histograms(self, images: np.ndarray, seed: int = 0) -> np.ndarray:
        ids = self.word_ids(images, seed)
        rows = np.repeat(np.arange(len(images)), KEYPOINTS)
        return np.bincount(rows * self.words + ids.ravel(), minlength=len(images) * self.words).reshape(len(images), -1).astype(np.uint32)


def features_for(words: np.ndarray, centroids: np.ndarray, rng: np.random.Generator) -> Features:
    """Features whose descriptors quantise to ``words``: each one its word's centroid plus noise."""
    descriptors = centroids[words] + rng.normal(0, 0.01, (len(words), centroids.shape[1])).astype(np.float32)
    keypoints = rng.uniform(0, 640, (len(words), 2)).astype(np.float32)
    return Features(keypoints, np.ones(len(words), np.float32), descriptors.astype(np.float32), (480, 640))


def _bootstrap(engine: RetrievalEngine, root: Path, rng: np.random.Generator, progress: Progress) -> np.ndarray:
    """Let the engine train its full vocabulary and the codec of its stored features from
    ``BOOTSTRAP`` images of clustered synthetic descriptors; returns the centroids it learnt."""
    words = engine.config.vocab_size
    anchors = rng.normal(size=(words, 128)).astype(np.float32)
    anchors /= np.linalg.norm(anchors, axis=1, keepdims=True)
    entries, given = [], {}
    for n in range(BOOTSTRAP):
        entry = _file(root, f"bootstrap/{n}.bin", n)
        entries.append(entry)
        given[entry.key] = features_for(rng.integers(0, words, KEYPOINTS), anchors, rng)
    progress("training the vocabulary")
    engine.add_features(entries, given, root)
    return engine.quantiser.centroids


def _file(root: Path, key: str, number: int) -> ImageEntry:
    """A tiny distinct file standing for an image whose features are given (the engine hashes files)."""
    path = root / key
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(number.to_bytes(8, "little"))
    return ImageEntry(path=path, key=key, label=key.split("/")[0], mask=None)


class _Timer:
    seconds = 0.0


def _timed(part: object, method: str) -> _Timer:
    """A timer of every call of ``part.method`` from now on (the part is the engine's, which
    this white-box benchmark measures from inside)."""
    timer, real = _Timer(), getattr(part, method)

    def timed(*args, **kwargs):
        began = time.perf_counter()
        try:
            return real(*args, **kwargs)
        finally:
            timer.seconds += time.perf_counter() - began

    setattr(part, method, timed)
    return timer


def _bulk_insert(engine: RetrievalEngine, collection: Collection, images: int, root: Path, progress: Progress) -> None:
    """The bulk of the collection as rows with histograms (no features stored), their links
    made (none: a million images' linking is what the 1% added measures per image)."""
    for first in range(0, images, BULK_BATCH):
        numbers = np.arange(first, min(first + BULK_BATCH, images))
        counts = collection.histograms(numbers)
        engine.parts().store.add_images([
            {"path": bulk_key(n), "root": str(root), "label": f"object_{n // VIEWS}", "width": 640, "height": 480,
             "n_keypoints": KEYPOINTS, "sha256": f"bulk-{n}", "indexed_at": now(), "words": encode_words(c), "linked": 1}
            for n, c in zip(numbers, counts)
        ])
        progress(f"inserted {numbers[-1] + 1:,} of {images:,} histograms")


def bulk_key(n: int) -> str:
    return f"bulk/{n % FOLDERS:02d}/{n}.png"


def _filtered_queries(engine: RetrievalEngine, queries: list[Features], encoded: np.ndarray) -> dict:
    """The queries again, filtered to one folder of the bulk (1% of the images): the whole
    query's time, the filter's ids read from the database, and the recall of the exact
    filtered top 100."""
    from ..index.filters import ImageFilter

    store, first_stage = engine.parts().store, engine.parts().first_stage
    reads = []
    for folder in range(1, 6):
        began = time.perf_counter()
        store.ids_matching(ImageFilter(under=f"bulk/{folder:02d}"))
        reads.append(1000 * (time.perf_counter() - began))
    kept = ImageFilter(under="bulk/07")
    engine.query(queries[0], k=RECALL_AT, rerank=0, under=kept.under)  # warm: the filter's ids read once
    times = []
    for features in queries:
        began = time.perf_counter()
        engine.query(features, k=RECALL_AT, rerank=0, under=kept.under)
        times.append(1000 * (time.perf_counter() - began))
    allowed = store.ids_matching(kept)
    rows = store.images_by_id(allowed.tolist())
    exact = encoded @ first_stage.exact_vectors(allowed.tolist(), rows).T
    recalls = []
    for vector, scores in zip(encoded, exact):
        found = {i for i, _ in first_stage.search(vector[None], RECALL_AT, {}, allowed=allowed)}
        best = set(allowed[np.argsort(-scores)[:RECALL_AT]].tolist())
        recalls.append(len(found & best) / len(best))
    return {"filtered_p50_ms": float(np.median(times)), "filtered_p95_ms": float(np.percentile(times, 95)),
            "filter_ids_ms": float(np.median(reads)), "filtered_recall_at_100": float(np.mean(recalls))}


def _exact_top(engine: RetrievalEngine, queries: np.ndarray, k: int) -> list[set[int]]:
    """The exact top-k ids of each encoded query, by brute force over every histogram."""
    vectors = engine.parts().first_stage.vectors()
    best_scores = np.full((len(queries), 0), -np.inf, np.float32)
    best_ids = np.zeros((len(queries), 0), np.int64)
    for ids, counts in engine.parts().store.histograms(engine.quantiser.size, chunk=20_000):
        scores = queries @ encode(counts, engine.config.encoding, vectors.idf).T
        best_scores = np.concatenate([best_scores, scores], axis=1)
        best_ids = np.concatenate([best_ids, np.broadcast_to(ids, scores.shape)], axis=1)
        keep = np.argsort(-best_scores, axis=1)[:, :k]
        best_scores, best_ids = np.take_along_axis(best_scores, keep, 1), np.take_along_axis(best_ids, keep, 1)
    return [set(row.tolist()) for row in best_ids]


def _reader_rss(index_dir: Path, query: Features, workdir: Path, rerank: int = 0) -> int:
    """Peak resident bytes of a new process that opens the index read-only and queries it,
    re-ranking ``rerank`` candidates (Linux's VmHWM: getrusage's maxrss would include this
    process's peak, kept across exec)."""
    query_file = workdir / "query.npz"
    np.savez(query_file, keypoints=query.keypoints, scores=query.scores, descriptors=query.descriptors)
    script = (
        "import sys, numpy as np\n"
        "from dalf_model import Features\n"
        "from dalf_retrieval.engine import RetrievalEngine\n"
        "engine = RetrievalEngine.open(sys.argv[1])\n"
        "with np.load(sys.argv[2]) as q:\n"
        "    features = Features(q['keypoints'], q['scores'], q['descriptors'], (480, 640))\n"
        f"engine.query(features, k={max(RECALL_AT, RERANK_K)}, rerank={rerank})\n"
        "print(next(l for l in open('/proc/self/status') if l.startswith('VmHWM')).split()[1])\n"
    )
    done = subprocess.run([sys.executable, "-c", script, str(index_dir), str(query_file)], check=True, capture_output=True, text=True)
    return 1024 * int(done.stdout.strip().splitlines()[-1])


def _index_one_image(index_dir: Path, folder: Path) -> float:
    """Seconds a new process takes to index a folder holding one new photo-like image."""
    folder.mkdir()
    noise = np.random.default_rng(3).integers(0, 256, (60, 80, 3), np.uint8)
    cv2.imwrite(str(folder / "new.png"), cv2.resize(noise, (640, 480), interpolation=cv2.INTER_CUBIC))
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "dalf_retrieval", "index", str(folder), "--index-dir", str(index_dir), "--quiet"],
                   check=True, capture_output=True)
    return time.perf_counter() - start


def _bulk_rerank_data(engine: RetrievalEngine, data: RerankData, images: int, progress: Progress) -> None:
    """Re-ranking data for every bulk image, as a compact index stores it."""
    for first in range(0, images, BULK_BATCH):
        engine.parts().features.save_blobs(data.blobs(np.arange(first, min(first + BULK_BATCH, images))))
        progress(f"stored re-ranking data of {min(first + BULK_BATCH, images):,} of {images:,} images")


def _rerank_latency(engine: RetrievalEngine, data: RerankData, picks: np.ndarray, first_stage: list[Features]) -> list[float]:
    """Milliseconds of each accurate-mode query (``query_features``: the first stage, the
    shortlist's data read and decoded, 100 candidates matched and verified)."""
    queries = [data.query(int(p), f) for p, f in zip(picks, first_stage)]
    engine.query(queries[0], k=RERANK_K, rerank=RERANK_SHORTLIST)  # warm
    times = []
    for features in queries:
        began = time.perf_counter()
        engine.query(features, k=RERANK_K, rerank=RERANK_SHORTLIST)
        times.append(1000 * (time.perf_counter() - began))
    return times


def bench_scale(
    images: int, progress: Progress = lambda message: None, workdir: Path | None = None, queries: int = QUERIES, search: str = "auto",
    rerank: bool = False,
) -> ScaleFigures:
    """Build an engine index of ``images`` synthetic images and measure it (module docstring);
    ``search`` as ``IndexConfig.search``; ``rerank``: the accurate mode too, re-ranking data
    stored for every image (``rerank_data``) and queries re-ranked."""
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        root, index_dir = Path(tmp) / "db", Path(tmp) / "idx"
        rng = np.random.default_rng(1)
        engine = RetrievalEngine.create(index_dir, IndexConfig(method="sift", search=search))  # the descriptors are synthetic anyway
        centroids = _bootstrap(engine, root, rng, progress)
        collection = Collection(len(centroids))
        _bulk_insert(engine, collection, images, root, progress)
        data = None
        if rerank:
            if engine.parts().features.codec is None:
                raise RuntimeError("the index trained no codec for its stored features from the bootstrap images")
            data = RerankData(engine.parts().features.codec, centroids.shape[1], VIEWS, KEYPOINTS)
            _bulk_rerank_data(engine, data, images, progress)
        progress("building the vectors")
        start = time.perf_counter()
        engine.parts().first_stage.rebuild()
        build = time.perf_counter() - start
        kind = engine.parts().first_stage.vectors().index.kind

        added = max(1, images // 100)
        updating = _timed(engine.parts().first_stage, "update")  # the vectors' share of adding
        start = time.perf_counter()
        for first in range(images, images + added, ADD_BATCH):
            numbers = np.arange(first, min(first + ADD_BATCH, images + added))
            word_ids = collection.word_ids(numbers, seed=1)
            entries = [_file(root, f"added/{n}.bin", int(n)) for n in numbers]
            given = {e.key: features_for(w, centroids, rng) for e, w in zip(entries, word_ids)}
            engine.add_features(entries, given, root)
            progress(f"added {numbers[-1] + 1 - images:,} of {added:,} images")
        add = time.perf_counter() - start
        vector_seconds = updating.seconds

        removed = [bulk_key(n) for n in rng.choice(images, min(100, images // 2), replace=False)]
        start = time.perf_counter()
        engine.remove(removed)
        remove = time.perf_counter() - start

        progress("querying")
        picks = rng.choice(images, queries, replace=False)
        query_features = [features_for(w, centroids, rng) for w in collection.word_ids(picks, seed=2)]  # other views
        engine.query(query_features[0], k=RECALL_AT, rerank=0)  # warm
        whole, times, found = [], [], []
        for features in query_features:
            began = time.perf_counter()
            engine.query(features, k=RECALL_AT, rerank=0)
            whole.append(1000 * (time.perf_counter() - began))
        idf = engine.parts().first_stage.vectors().idf
        encoded = np.concatenate([encode(engine.quantiser.counts(f.descriptors)[None], engine.config.encoding, idf) for f in query_features])
        for vector in encoded:  # the stage query_features runs once the query is quantised
            began = time.perf_counter()
            hits = engine.parts().first_stage.search(vector[None], RECALL_AT, {})
            times.append(1000 * (time.perf_counter() - began))
            found.append({image_id for image_id, _ in hits})
        filtered = _filtered_queries(engine, query_features, encoded)
        rerank_times = []
        if data is not None:
            progress("querying with re-ranking")
            rerank_times = _rerank_latency(engine, data, picks, query_features)
        progress("exact search for recall")
        exact = _exact_top(engine, encoded, RECALL_AT)
        recall = float(np.mean([len(f & e) / len(e) for f, e in zip(found, exact)]))

        stored_rows, stored_bytes = engine.parts().features.stored_bytes()
        engine.close()
        progress("indexing one more image with the CLI")
        one_image = _index_one_image(index_dir, Path(tmp) / "one")
        progress("measuring a reader's memory")
        rss = _reader_rss(index_dir, query_features[0], Path(tmp))
        rerank_rss = _reader_rss(index_dir, data.query(int(picks[0]), query_features[0]), Path(tmp), RERANK_SHORTLIST) if data else None
        sizes = {p.name: p.stat().st_size for p in index_dir.iterdir() if p.is_file()}
        features_bytes = sum(v for k, v in sizes.items() if k.startswith("features"))
        index_bytes = sum(sizes.values()) - features_bytes
        total = images + added - len(removed) + BOOTSTRAP + 1
    accurate = (stored_bytes // max(stored_rows, 1), float(np.median(rerank_times)), float(np.percentile(rerank_times, 95)), rerank_rss) if data else ()
    return ScaleFigures(
        images, kind, build, add, vector_seconds, remove,
        float(np.median(times)), float(np.percentile(times, 95)), float(np.median(whole)), recall, one_image, rss,
        index_bytes // total, features_bytes // max(stored_rows, 1), *accurate,
        query_features_p95_ms=float(np.percentile(whole, 95)), **filtered,
    )


def format_accurate(figures: list[ScaleFigures]) -> list[str]:
    """The accurate mode's lines, for the sizes that measured it."""
    measured = [f for f in figures if f.query_rerank_p50_ms is not None]
    if not measured:
        return []
    lines = [f"accurate mode: k={RERANK_K}, {RERANK_SHORTLIST} candidates re-ranked from compact data (extraction excluded)",
             f"{'images':>9} {'rerank B/img':>12} {'p50 ms':>7} {'p95 ms':>7} {'RSS MB':>7} {'disk GB':>8}"]
    for f in measured:
        disk = (f.disk_bytes_per_image + f.feature_bytes_per_image) * f.images / 1e9
        lines.append(f"{f.images:>9,} {f.rerank_bytes_per_image:>12,} {f.query_rerank_p50_ms:>7.1f} {f.query_rerank_p95_ms:>7.1f} "
                     f"{f.rerank_rss_bytes / 2**20:>7.0f} {disk:>8.1f}")
    return lines


def format_scale(figures: list[ScaleFigures]) -> str:
    lines = ["engine at scale (synthetic histograms; benchmark/scale.py)",
             f"{'images':>9} {'kind':>10} {'build s':>8} {'+1% s':>7} {'(vectors)':>9} {'-100 s':>7} "
             f"{'p50 ms':>7} {'p95 ms':>7} {'recall@100':>10} {'+1 CLI s':>8} {'RSS MB':>7} {'B/image':>8} {'feat B/img':>10}"]
    for f in figures:
        lines.append(
            f"{f.images:>9,} {f.kind:>10} {f.build_s:>8.1f} {f.add_1pct_s:>7.1f} {f.add_1pct_vectors_s:>9.2f} {f.remove_100_s:>7.2f} "
            f"{f.query_p50_ms:>7.2f} {f.query_p95_ms:>7.2f} {f.recall_at_100:>10.3f} {f.index_one_image_s:>8.1f} {f.rss_bytes / 2**20:>7.0f} "
            f"{f.disk_bytes_per_image:>8,} {f.feature_bytes_per_image:>10,}"
        )
    for f in figures:
        lines.append(f"{f.images:,} images: adding 1% took {f.add_1pct_s / f.build_s:.1%} of a full rebuild of the vectors")
    for f in figures:
        if f.filtered_p95_ms is not None:
            lines.append(f"{f.images:,} images, a filter keeping 1% (one folder): query p50 {f.filtered_p50_ms:.2f} ms, p95 "
                         f"{f.filtered_p95_ms:.2f} ms vs {f.query_features_p95_ms:.2f} ms unfiltered "
                         f"({f.filtered_p95_ms / f.query_features_p95_ms:.2f}x); its ids read in {f.filter_ids_ms:.1f} ms; "
                         f"recall@100 of the exact filtered top 100 {f.filtered_recall_at_100:.3f}")
    return "\n".join(lines + format_accurate(figures))


def as_json(figures: ScaleFigures) -> str:
    return json.dumps(asdict(figures))


__all__ = ["ScaleFigures", "bench_scale", "format_scale", "as_json"]
