"""The engine-at-scale benchmark (bench-retrieval --images): real figures through the engine."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dalf_retrieval.benchmark import scale
from dalf_retrieval.index.first_stage import FirstStage
from dalf_retrieval.cli import app

KEYS = {"images", "build_s", "add_1pct_s", "remove_100_s", "query_p50_ms", "query_p95_ms", "recall_at_100", "rss_bytes", "disk_bytes_per_image"}


@pytest.mark.slow  # 1,000 images
def test_cli_prints_one_json_object_per_size(tmp_path):
    result = CliRunner().invoke(app, ["bench-retrieval", "--images", "1000", "--json", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert KEYS <= figures.keys() and figures["images"] == 1000 and figures["kind"] == "exact"
    assert figures["recall_at_100"] == 1.0  # exact search is the reference itself
    assert figures["rss_bytes"] > 10**7 and figures["disk_bytes_per_image"] > 1000 and figures["build_s"] > 0
    assert figures["query_p95_ms"] >= figures["query_p50_ms"] > 0


@pytest.mark.slow  # 1,500 images
def test_compressed_index_recall_and_incremental_updates(tmp_path, monkeypatch):
    rebuilt_by_updates = []
    rebuild = FirstStage.rebuild
    monkeypatch.setattr(FirstStage, "rebuild", lambda self, previous=None: rebuilt_by_updates.append(previous is not None) or rebuild(self, previous))
    figures = scale.bench_scale(1500, workdir=tmp_path, queries=10, search="compressed")
    assert figures.kind == "compressed" and figures.recall_at_100 > 0.6  # a small index probes few lists; docs/scale.md: 10^5, 10^6
    # one rebuild, the removal's (100 of 1,540 is past the share of removed vectors kept apart): the added images were appended
    assert rebuilt_by_updates.count(True) == 1


def test_synthetic_views_share_words():
    collection = scale.Collection(500)
    counts = collection.histograms(np.arange(10))
    same = np.minimum(counts[0], counts[1]).sum()  # views 0 and 1 of object 0
    other = np.minimum(counts[0], counts[5]).sum()  # object 1
    assert counts.sum(1).tolist() == [scale.KEYPOINTS] * 10 and same > 1.2 * other
