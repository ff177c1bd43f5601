"""The engine-at-scale benchmark (bench-retrieval --images): real figures through the engine."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dalf_model import Features
from dalf_retrieval.benchmark import scale
from dalf_retrieval.benchmark.remembered import trainings
from dalf_retrieval.benchmark.rerank_data import RerankData
from dalf_retrieval.index import codec
from dalf_retrieval.index.features_store import decode_features
from dalf_retrieval.rerank import match_evidence
from dalf_retrieval.index.first_stage import FirstStage
from dalf_retrieval.cli import app

KEYS = {"images", "build_s", "add_1pct_s", "remove_100_s", "query_p50_ms", "query_p95_ms", "recall_at_100", "rss_bytes", "disk_bytes_per_image"}


@pytest.fixture(scope="module", autouse=True)
def bootstrapped_once():
    """Every run of ``bench_scale`` bootstraps its index from the same seeded descriptors, so
    it trains the same 2,000-word vocabulary and the same codec (about 20 s of CPU): the first
    test here trains them, the others are handed copies (``remembered``, as the benchmark's
    own runs share them); each still runs the whole engine path after that."""
    with trainings():
        yield


@pytest.mark.slow  # 1,000 images (the least the command takes)
def test_cli_prints_one_json_object_per_size(tmp_path, monkeypatch):
    # 3 queries of each kind rather than 200: percentiles, recall and memory all the same
    monkeypatch.setattr(scale, "bench_scale", functools.partial(scale.bench_scale, queries=3))
    result = CliRunner().invoke(app, ["bench-retrieval", "--images", "1000", "--rerank", "--json", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert KEYS <= figures.keys() and figures["images"] == 1000 and figures["kind"] == "exact"
    assert figures["recall_at_100"] == 1.0  # exact search is the reference itself
    assert figures["rss_bytes"] > 10**7 and figures["disk_bytes_per_image"] > 1000 and figures["build_s"] > 0
    assert figures["index_one_image_s"] > 0 and figures["add_1pct_s"] > figures["add_1pct_vectors_s"] > 0
    assert figures["query_p95_ms"] >= figures["query_p50_ms"] > 0
    # the accurate mode: compact data stored for every image, queries re-ranking 100 candidates
    assert 10_000 < figures["rerank_bytes_per_image"] <= 16 * 1024
    assert figures["query_rerank_p95_ms"] >= figures["query_rerank_p50_ms"] > figures["query_p50_ms"]
    assert figures["rerank_rss_bytes"] > 10**7


def test_synthetic_rerank_data_verifies_views_of_the_query_object_only(monkeypatch):
    monkeypatch.setattr(codec, "MIN_TRAINING", 1000)
    rng = np.random.default_rng(0)
    trained = codec.train_codec(rng.standard_normal((2000, 32)).astype(np.float32), codec.CodecSpec(8, 200))
    data = RerankData(trained, 32, scale.VIEWS, 1000)
    first_stage = Features(rng.uniform(0, 400, (300, 2)).astype(np.float32), np.ones(300, np.float32),
                           rng.standard_normal((300, 32)).astype(np.float32), (480, 640))
    query = data.query(0, first_stage)
    assert len(query) == 300 and np.array_equal(query.descriptors[:100], first_stage.descriptors[:100])
    verified = {}
    for sha, blob in data.blobs(np.array([1, 2, 7]), sha="image-{}"):  # 1 and 2: views of the query's object
        keypoints, scores, descriptors, extracted = decode_features(blob, lambda ident: trained)
        assert extracted == 1000 and len(keypoints) == 200
        verified[sha] = match_evidence(query, Features(keypoints, scores, descriptors, (480, 640))).verified
    assert min(verified["image-1"], verified["image-2"]) > 50 > 5 * verified["image-7"]


@pytest.mark.slow  # 1,100 images: about the least that, 100 removed, keep the 1,024 a compressed index needs (fewer: exact)
def test_compressed_index_recall_and_incremental_updates(tmp_path, monkeypatch):
    rebuilt_by_updates = []  # the kind of index each rebuild an update made left
    rebuild = FirstStage.rebuild

    def counted(self, previous=None, **kw):
        rebuild(self, previous, **kw)
        if previous is not None:
            rebuilt_by_updates.append(self.vectors().index.kind)

    monkeypatch.setattr(FirstStage, "rebuild", counted)
    figures = scale.bench_scale(1100, workdir=tmp_path, queries=10, search="compressed")
    assert figures.kind == "compressed" and figures.recall_at_100 > 0.6  # a small index probes few lists; docs/scale.md: 10^5, 10^6
    assert figures.index_one_image_s > 0 and figures.rss_bytes > 10**7  # new processes indexed into its checkpoint and read it
    # one rebuild, the removal's (100 of 1,171 is past the share of removed vectors kept apart): the added images were
    # appended; and compressed still (1,071 images), so the recall measured after it is the compressed index's
    assert rebuilt_by_updates == ["compressed"]


def test_synthetic_views_share_words():
    collection = scale.Collection(500)
    counts = collection.histograms(np.arange(10))
    same = np.minimum(counts[0], counts[1]).sum()  # views 0 and 1 of object 0
    other = np.minimum(counts[0], counts[5]).sum()  # object 1
    assert counts.sum(1).tolist() == [scale.KEYPOINTS] * 10 and same > 1.2 * other
