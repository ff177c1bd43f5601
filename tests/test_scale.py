"""The engine-at-scale benchmark (bench-retrieval --images): real figures through the engine."""

from __future__ import annotations

import json

import numpy as np

from typer.testing import CliRunner

from dalf_retrieval.benchmark import scale
from dalf_retrieval.cli import app

KEYS = {"images", "build_s", "add_1pct_s", "remove_100_s", "query_p50_ms", "query_p95_ms", "recall_at_100", "rss_bytes", "disk_bytes_per_image"}


def test_cli_prints_one_json_object_per_size(tmp_path):
    result = CliRunner().invoke(app, ["bench-retrieval", "--images", "1000", "--json", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert KEYS <= figures.keys() and figures["images"] == 1000 and figures["kind"] == "exact"
    assert figures["recall_at_100"] == 1.0  # exact search is the reference itself
    assert figures["rss_bytes"] > 10**7 and figures["disk_bytes_per_image"] > 1000 and figures["build_s"] > 0
    assert figures["query_p95_ms"] >= figures["query_p50_ms"] > 0


def test_compressed_index_recall_and_incremental_updates(tmp_path):
    figures = scale.bench_scale(1500, workdir=tmp_path, queries=10, search="compressed")
    assert figures.kind == "compressed" and figures.recall_at_100 > 0.6  # a small index probes few lists; README: 10^5, 10^6
    assert figures.add_1pct_vectors_s < figures.build_s  # appended, not rebuilt


def test_synthetic_views_share_words():
    collection = scale.Collection(500)
    counts = collection.histograms(np.arange(10))
    same = np.minimum(counts[0], counts[1]).sum()  # views 0 and 1 of object 0
    other = np.minimum(counts[0], counts[5]).sum()  # object 1
    assert counts.sum(1).tolist() == [scale.KEYPOINTS] * 10 and same > 1.2 * other
