"""The benchmark's feature cache: an extraction stopped part-way goes on from its last chunk,
extracting only what no chunk holds, and ends as one complete file with the same features."""

from __future__ import annotations

import numpy as np
import pytest
from fake_method import FakeMethod

from dalf_retrieval.benchmark import feature_cache
from dalf_retrieval.benchmark.dataset import load_dataset
from dalf_retrieval.benchmark.runner import extract_all


class Counting(FakeMethod):
    """The fake method, counting its extractions, stopping (as Ctrl-C would) at the ``stop``-th."""

    def __init__(self, stop: int | None = None):
        super().__init__()
        self.calls, self.stop = 0, stop

    def extract(self, image, mask):
        self.calls += 1
        if self.calls == self.stop:
            raise KeyboardInterrupt
        return super().extract(image, mask)


def test_a_stopped_extraction_resumes_from_its_last_chunk(tiny_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(feature_cache, "CHUNK_IMAGES", 3)
    dataset = load_dataset(tiny_dataset)
    keys, cache = sorted(dataset.entries), tmp_path / "cache"
    assert len(keys) > 7
    with pytest.raises(KeyboardInterrupt):
        extract_all(dataset, Counting(stop=8), cache)  # two chunks of 3 saved, the 7th image extracted and lost
    parts = list(cache.rglob("chunk-*.npz"))
    assert len(parts) == 2
    again = Counting()
    features, per_image, cached = extract_all(dataset, again, cache)
    assert again.calls == len(keys) - 6 and not cached and per_image > 0  # only what no chunk held
    assert not list(cache.rglob("chunk-*.npz")) and not list(cache.rglob("*.parts"))  # merged into one file
    reference, _, _ = extract_all(dataset, FakeMethod(), None)
    for key in keys:
        assert np.array_equal(features[key].descriptors, reference[key].descriptors)
        assert np.array_equal(features[key].keypoints, reference[key].keypoints)
    last = Counting()
    assert extract_all(dataset, last, cache)[2] and last.calls == 0  # complete: read, nothing extracted
