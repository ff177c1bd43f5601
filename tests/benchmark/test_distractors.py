"""Generated distractors in the benchmark's database: drawn once, the same for a seed whatever
the count, of the dataset's kind, their features cached, a row set per count."""

from __future__ import annotations

import json

import cv2
import pytest

from dalf_retrieval.benchmark import BenchmarkConfig, run_benchmark
from dalf_retrieval.benchmark import runner
from dalf_retrieval.benchmark.distractors import make_distractors
from dalf_retrieval.errors import RetrievalError


@pytest.mark.parametrize("kind", ["hard", "default"])
def test_a_smaller_set_is_the_start_of_a_larger_one_and_nothing_is_drawn_twice(tmp_path, kind):
    few = make_distractors(tmp_path / "few", 2, kind, (160, 120), seed=5)
    many = make_distractors(tmp_path / "many", 4, kind, (160, 120), seed=5)
    assert [p.read_bytes() for p in few] == [p.read_bytes() for p in many[:2]]
    assert many[2].read_bytes() != many[3].read_bytes()
    for path in many:
        image, mask = cv2.imread(str(path)), cv2.imread(str(path.with_name(path.stem + ".mask.png")), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (120, 160, 3) and mask.shape == (120, 160) and 0 < (mask > 0).mean() < 1
    times = [p.stat().st_mtime_ns for p in many]
    assert make_distractors(tmp_path / "many", 4, kind, (160, 120), seed=5) == many
    assert [p.stat().st_mtime_ns for p in many] == times
    other = make_distractors(tmp_path / "other", 1, kind, (160, 120), seed=6)
    assert other[0].read_bytes() != many[0].read_bytes()


def test_drawn_on_every_core_as_in_one_process(tmp_path):
    """From 16 missing images on, a pool of processes draws them: the same images."""
    serial = make_distractors(tmp_path / "serial", 4, "hard", (160, 120), seed=5)
    pooled = make_distractors(tmp_path / "pooled", 17, "hard", (160, 120), seed=5)
    assert [p.read_bytes() for p in serial] == [p.read_bytes() for p in pooled[:4]] and all(p.is_file() for p in pooled)


def test_the_benchmark_reports_each_count_and_reads_their_features_back(tiny_dataset, tmp_path, monkeypatch):
    config = BenchmarkConfig(vocab_size=20, sample=1000, encodings=("sqrt-tfidf",), distractors=(0, 6))
    results, paths = run_benchmark(tiny_dataset, ["sift"], tmp_path / "out", config=config)
    assert [(r.name, r.distractors) for r in results] == [("sift", 0), ("sift +6 distractors", 6)]
    data = json.loads(paths["results.json"].read_text())
    assert data["settings"]["distractors"] == [0, 6]
    assert data["methods"]["sift +6 distractors"]["distractors"] == 6
    assert 0 <= data["methods"]["sift +6 distractors"]["sqrt-tfidf"]["first_stage_recall"] <= 100
    assert "| sift +6 distractors | sqrt-tfidf | 6 | 13 |" in paths["results.md"].read_text()  # 7 database images + 6
    extracted = []
    monkeypatch.setattr(runner, "bounded_features", lambda *args, **kwargs: extracted.append(args) or pytest.fail("extracted again"))
    again, _ = run_benchmark(tiny_dataset, ["sift"], tmp_path / "again", config=BenchmarkConfig(vocab_size=20, sample=1000, encodings=("sqrt-tfidf",), distractors=(3,)))
    assert not extracted and again[0].distractors == 3  # the features of the first 6 were cached with them


def test_distractor_counts_are_checked():
    for bad in ((), (-1,), (5, 5)):
        with pytest.raises(RetrievalError, match="distractor counts must be distinct and >= 0"):
            BenchmarkConfig(distractors=bad).checked()


def test_the_command_line_takes_counts_and_refuses_anything_else(tiny_dataset, tmp_path):
    from typer.testing import CliRunner

    from dalf_retrieval.cli import app

    bad = CliRunner().invoke(app, ["benchmark", str(tiny_dataset), "--methods", "sift", "--distractors", "0,many"])
    assert bad.exit_code == 1 and "--distractors takes counts separated by commas" in bad.output
    assert len(bad.output.strip().splitlines()) == 1
    good = CliRunner().invoke(app, ["benchmark", str(tiny_dataset), "--methods", "sift", "--distractors", "0,2", "--vocab-size", "20",
                                    "--sample", "1000", "--encodings", "sqrt-tfidf", "--out", str(tmp_path / "o"), "-q"])
    assert good.exit_code == 0, good.output
    assert "| sift +2 distractors | sqrt-tfidf | 2 | 9 |" in good.stdout
