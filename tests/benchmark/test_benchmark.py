"""A tiny end-to-end benchmark run, its outputs, its cache, and the CLI commands around it."""

from __future__ import annotations

import json

import cv2
import pytest
from typer.testing import CliRunner

from dalf_retrieval.benchmark import BenchmarkConfig, run_benchmark
from dalf_retrieval.cli import app

runner = CliRunner()


def test_end_to_end(tiny_dataset, tmp_path, weights_path):
    results, paths = run_benchmark(tiny_dataset, ["dalf", "sift", "orb"], tmp_path / "out", config=BenchmarkConfig(vocab_size=20, sample=1500))
    data = json.loads(paths["results.json"].read_text())
    assert data["dataset"]["objects"] == 3 and data["dataset"]["queries"] == 3 and data["dataset"]["database"] == 7
    for method in ("dalf", "sift", "orb"):
        entry = data["methods"][method]
        assert entry["seconds_per_image"] > 0 and entry["features_from_cache"] is False
        for encoding in ("paper", "tfidf", "sqrt-tfidf"):
            accuracies = entry[encoding]["accuracy_at_k"]
            assert len(accuracies) == 20 and all(0 <= a <= 100 for a in accuracies)
            assert entry[encoding]["auc"] == pytest.approx(sum(accuracies) / 20, abs=1e-3)
    assert "| dalf | tfidf |" in paths["results.md"].read_text()
    for picture in ("accuracy_at_k.png", "retrievals.png"):
        assert cv2.imread(str(paths[picture])) is not None
    again, _ = run_benchmark(tiny_dataset, ["dalf", "sift"], tmp_path / "out2", config=BenchmarkConfig(vocab_size=20, sample=1500))
    assert all(r.cached for r in again)
    shrunk, paths = run_benchmark(tiny_dataset, ["sift"], tmp_path / "out3", config=BenchmarkConfig(vocab_size=10, sample=1500, mask_margin=8))
    assert not shrunk[0].cached  # other masks, other features
    assert json.loads(paths["results.json"].read_text())["settings"]["mask_margin"] == 8
    assert again[0].encodings["tfidf"].auc == results[0].encodings["tfidf"].auc


def test_cli_benchmark_and_errors(tiny_dataset, tmp_path, weights_path):
    result = runner.invoke(app, ["benchmark", str(tiny_dataset), "--methods", "sift", "--out", str(tmp_path / "o"),
                                 "--vocab-size", "20", "--sample", "1000", "-q"])
    assert result.exit_code == 0, result.output
    assert "| sift | tfidf |" in result.stdout and "s per image" in result.stdout
    bad = runner.invoke(app, ["benchmark", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")])
    assert bad.exit_code == 1 and "not a directory" in bad.output and len(bad.output.strip().splitlines()) == 1
    bad = runner.invoke(app, ["benchmark", str(tiny_dataset), "--methods", "surf"])
    assert bad.exit_code == 1 and "unknown method 'surf'" in bad.output


def test_cli_make_dataset(tmp_path):
    result = runner.invoke(app, ["make-dataset", str(tmp_path / "d"), "--objects", "2", "--views", "2",
                                 "--distractors", "1", "--width", "120", "--height", "90", "--no-real-objects", "-q"])
    assert result.exit_code == 0, result.output
    assert "5 images: 2 objects (0 real), 1 distractors" in result.stdout
    again = runner.invoke(app, ["make-dataset", str(tmp_path / "d")])
    assert again.exit_code == 1 and "not empty" in again.output


@pytest.mark.slow
def test_demo(tmp_path, weights_path):
    # the smallest demo dataset: 2 objects (a query and a database view each) and 2 distractors
    result = runner.invoke(app, ["demo", "--dir", str(tmp_path / "demo"), "--objects", "2", "--views", "2"])
    assert result.exit_code == 0, result.output
    assert "| dalf | tfidf |" in result.stdout and "| sift | tfidf |" in result.stdout
    for name in ("results.json", "accuracy_at_k.png", "retrievals.png"):
        assert (tmp_path / "demo" / "benchmark" / name).is_file()
    assert (tmp_path / "demo" / "index" / "index.sqlite").is_file()
    assert (tmp_path / "demo" / "dataset" / "views.json").is_file()  # the hard preset: users' kind of photo


def test_demo_checks_the_weights_before_any_work(tmp_path):
    result = runner.invoke(app, ["demo", "--dir", str(tmp_path / "demo"), "--weights", str(tmp_path / "none.pth")])
    assert result.exit_code == 1 and f"{tmp_path / 'none.pth'}: weights file not found" in result.output
    assert not (tmp_path / "demo").exists()


def test_protocols_paper_and_engine(tiny_dataset, tmp_path, weights_path):
    result = runner.invoke(app, ["benchmark", str(tiny_dataset), "--methods", "sift", "--vocab-size", "20",
                                 "--sample", "1500", "--out", str(tmp_path / "engine"), "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "engine" / "results.json").read_text())["settings"]["rerank"] == 100
    paper = runner.invoke(app, ["benchmark", str(tiny_dataset), "--methods", "sift", "--protocol", "paper",
                                "--vocab-size", "20", "--out", str(tmp_path / "paper"), "-q"])
    assert paper.exit_code == 1 and "vocabulary of 300 words" in paper.output  # the paper's 300 words, always
    _, paths = run_benchmark(tiny_dataset, ["sift"], tmp_path / "plain", config=BenchmarkConfig(vocab_size=20, sample=1500, rerank=0))
    assert json.loads(paths["results.json"].read_text())["settings"]["rerank"] == 0
    bad = runner.invoke(app, ["benchmark", str(tiny_dataset), "--protocol", "cvpr"])
    assert bad.exit_code == 1 and "unknown protocol 'cvpr'" in bad.output


def test_unmasked_queries_against_the_masked_database(tiny_dataset, tmp_path, weights_path):
    from dalf_retrieval.benchmark.dataset import load_dataset
    from dalf_retrieval.benchmark.runner import extract_all
    from dalf_retrieval.methods import make_method

    dataset = load_dataset(tiny_dataset)
    method = make_method("sift")
    masked, _, _ = extract_all(dataset, method, tmp_path / "cache")
    whole, _, cached = extract_all(dataset, method, tmp_path / "cache", keys=dataset.queries, use_masks=False)
    assert set(whole) == set(dataset.queries) and not cached
    assert all(len(whole[q]) > len(masked[q]) for q in dataset.queries)  # the background adds features
    assert extract_all(dataset, method, tmp_path / "cache", keys=dataset.queries, use_masks=False)[2]  # cached apart
    result = runner.invoke(app, ["benchmark", str(tiny_dataset), "--methods", "sift", "--query-masks", "none",
                                 "--vocab-size", "20", "--sample", "1500", "--out", str(tmp_path / "o"), "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "o" / "results.json").read_text())["settings"]["query_masks"] == "none"
    bad = runner.invoke(app, ["benchmark", str(tiny_dataset), "--query-masks", "maybe"])
    assert bad.exit_code == 1 and "unknown --query-masks 'maybe'" in bad.output


def test_confident_hits_are_counted_against_the_truth(tmp_path):
    from pathlib import Path

    from dalf_retrieval.benchmark.dataset import Dataset
    from dalf_retrieval.benchmark.runner import confidence_counts

    labels = {"a/0.png": "a", "a/1.png": "a", "a/2.png": "a", "b/0.png": "b", "b/1.png": "b", "c.png": "c.png"}
    dataset = Dataset(Path(tmp_path), {}, ["a/0.png", "b/0.png"], ["a/1.png", "a/2.png", "b/1.png", "c.png"], labels)
    rankings = {"a/0.png": ["a/1.png", "c.png", "a/2.png"], "b/0.png": ["c.png", "b/1.png"]}
    confident = {"a/0.png": [True, False, True], "b/0.png": [True, False]}
    assert confidence_counts(dataset, rankings, confident) == {
        "unrelated": 2, "unrelated_confident": 1, "relevant": 3, "relevant_confident": 2,
        "first_confident_right": 1, "first_confident_wrong": 1, "queries": 2, "unrelated_pairs": 2 + 3,
    }


def test_end_to_end_reports_confidence_and_takes_encodings(tiny_dataset, tmp_path, weights_path):
    results, paths = run_benchmark(tiny_dataset, ["sift"], tmp_path / "out", config=BenchmarkConfig(vocab_size=20, sample=1500, encodings=("tfidf",)))
    data = json.loads(paths["results.json"].read_text())
    assert set(data["methods"]["sift"]) == {"tfidf", "seconds_per_image", "features_from_cache", "distractors"}
    counts = data["methods"]["sift"]["tfidf"]["confident"]
    assert counts["queries"] == 3 and counts["relevant"] + counts["unrelated"] > 0
    assert "Confident hits among each query's top 20" in paths["results.md"].read_text()
    with pytest.raises(Exception, match="unknown encoding"):
        run_benchmark(tiny_dataset, ["sift"], tmp_path / "out", config=BenchmarkConfig(encodings=("bm25",)))


def test_bench_defaults_times_both_sides_and_reports_the_ratio(tiny_dataset, weights_path):
    result = runner.invoke(app, ["bench-defaults", str(tiny_dataset), "--images", "5", "--queries", "2", "-q"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert lines[1].startswith("previous") and lines[2].startswith("no regions") and lines[3].startswith("today") and "of 2" in lines[3]
    assert lines[4].startswith("ratio today / previous: indexing ") and "query " in lines[4]
    assert lines[5].startswith("ratio today / no regions: query ")
    bad = runner.invoke(app, ["bench-defaults", str(tiny_dataset), "--images", "1"])
    assert bad.exit_code == 1 and "--images must be at least 2" in bad.output


def test_shared_extractions_extract_once_and_replay_the_time_it_took():
    import numpy as np

    from dalf_model import Features
    from dalf_retrieval.benchmark.shared_extractions import SharedExtractions, replayed_seconds

    class Counting:
        name = engine_name = "counting"
        precision, top_k, descriptor_dim, identity, config = "float32", 8, 2, "x", "c"
        calls = 0

        def with_top_k(self, top_k):
            return self

        def extract(self, image, mask):
            Counting.calls += 1
            return Features.empty(image.shape[:2], 2)

    shared = SharedExtractions(Counting())
    image = np.zeros((4, 5), np.uint8)
    first = shared.extract(image, None)
    ((_, seconds),) = shared.memory.results.values()
    assert shared.extract(image, None) is first and shared.with_top_k(4).memory is shared.memory
    assert Counting.calls == 1 and replayed_seconds(shared) == seconds > 0
    shared.extract(image, np.ones((4, 5), np.uint8))  # another mask: another extraction
    assert Counting.calls == 2 and replayed_seconds(Counting()) == 0.0
