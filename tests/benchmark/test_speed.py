"""The engine's speed benchmark (bench-retrieval): its figures are real and its report complete."""

from __future__ import annotations

import numpy as np
from fake_method import FakeMethod

from dalf_model import Features
from dalf_retrieval.benchmark import speed


def test_synthetic_views_stay_unit_vectors_and_disguised_ones_differ():
    rng = np.random.default_rng(0)
    descriptors = rng.normal(size=(50, 128)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    base = Features(rng.uniform(0, 100, (50, 2)).astype(np.float32), np.zeros(50, np.float32), descriptors, (100, 100))
    near, other = speed.jittered(base, rng), speed.disguised(base, rng)
    assert np.allclose(np.linalg.norm(near.descriptors, axis=1), 1, atol=1e-5)
    assert np.allclose(np.linalg.norm(other.descriptors, axis=1), 1, atol=1e-5)
    assert (near.descriptors * base.descriptors).sum(1).min() > 0.9  # the same view, moved a little
    assert np.abs((other.descriptors * base.descriptors).sum(1)).mean() < 0.3  # another object


def test_rerank_at_scale_measures_both_modes(monkeypatch):
    # the fake method's features, of views a quarter of the command's 640 x 480 each way (240
    # keypoints): what is measured is the index built from their copies and the two kinds of
    # query, the same whatever method extracted them (DALF's features are tests/model's)
    monkeypatch.setattr(speed, "DALFMethod", lambda weights=None: FakeMethod())
    figures = speed.bench_rerank_at_scale(images=40, repeats=1, size=(160, 120))
    assert figures.images == 40 and len(figures.plain_ms) == len(figures.reranked_ms) == 1
    assert figures.reranked_found == speed.SCALE_VIEWS  # the query's own object's views come first
    assert "re-ranking 100 candidates" in speed.format_report(None, figures)
