"""Generated distractors in the benchmark's database: drawn once, the same for a seed whatever
the count, of the dataset's kind, their features cached, a row set per count."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dalf_retrieval.benchmark import BenchmarkConfig, run_benchmark
from dalf_retrieval.benchmark import runner
from dalf_retrieval.benchmark import hard, synth
from dalf_retrieval.benchmark.distractors import make_distractors, printed_sheet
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


def _homography_inliers(sheet: np.ndarray, photo: np.ndarray) -> int:
    """Points of ``photo`` that SIFT matches of ``sheet`` explained by one homography land on
    (distinct points: many sheet points matched to one photo point are one match)."""
    sift = cv2.SIFT_create()
    points_a, descriptors_a = sift.detectAndCompute(cv2.cvtColor(sheet, cv2.COLOR_RGB2GRAY), None)
    points_b, descriptors_b = sift.detectAndCompute(cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY), None)
    pairs = [m for m, n in cv2.BFMatcher().knnMatch(descriptors_a, descriptors_b, k=2) if m.distance < 0.8 * n.distance]
    if len(pairs) < 4:
        return len(pairs)
    source = np.float32([points_a[m.queryIdx].pt for m in pairs])
    target = np.float32([points_b[m.trainIdx].pt for m in pairs])
    _, inliers = cv2.findHomography(source, target, cv2.RANSAC, 5.0)
    return 0 if inliers is None else len(np.unique(target[inliers.ravel() > 0].round(), axis=0))


def test_a_sheet_shows_no_scene_photo_and_no_other_sheet():
    """A distractor's sheet must not verify against the photos the hard preset's views lie
    in (a window of one would match a query's own background), nor against another sheet."""
    sheets = [printed_sheet(np.random.default_rng([3, i])) for i in range(3)]
    scenes = [synth.read_packaged_photo(*p) for p in hard.SCENE_PHOTOS]
    assert all(len(cv2.SIFT_create().detect(cv2.cvtColor(s, cv2.COLOR_RGB2GRAY))) > 50 for s in sheets)  # textured
    assert max(_homography_inliers(sheet, scene) for sheet in sheets for scene in scenes) < 12
    assert max(_homography_inliers(sheets[0], other) for other in sheets[1:]) < 12
    window = scenes[0][100:300, 150:350]  # what the first generator printed: a scene's window, which verifies
    assert _homography_inliers(np.ascontiguousarray(np.rot90(window)), scenes[0]) > 40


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
