"""Compact re-ranking data: the codec's settings, training and files, and the compact blobs
the feature store writes and reads."""

from __future__ import annotations

import numpy as np
import pytest

from dalf_model import Features
from dalf_retrieval.config import IndexConfig, validate
from dalf_retrieval.errors import DamagedIndexError, RetrievalError
from dalf_retrieval.index import codec as codec_module
from dalf_retrieval.index.codec import COMPACT_SPEC, Codec, CodecSpec, train_codec
from dalf_retrieval.benchmark.remembered import trainings
from dalf_retrieval.index.features_store import COMPACT_HEADER, HEADER, POSITION_STEPS, FeatureStore


def clustered(count: int, dims: int = 32, seed: int = 0) -> np.ndarray:
    """Descriptors around 50 centres, normalised: something a codec can learn."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((50, dims))
    points = centres[rng.integers(0, 50, count)] + 0.3 * rng.standard_normal((count, dims))
    return (points / np.linalg.norm(points, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture
def small_training(monkeypatch):
    """Codecs may train on as few as 1,000 samples: the tests train 4-byte codecs on 1,000, a
    quarter of a second each (FAISS's time grows with the samples and the sub-quantisers)."""
    monkeypatch.setattr(codec_module, "MIN_TRAINING", 1000)


def test_stored_features_settings_are_parsed_and_checked():
    assert CodecSpec.parse("full") is None
    assert CodecSpec.parse("compact") == CodecSpec.parse(COMPACT_SPEC)
    assert CodecSpec.parse("opq16x512") == CodecSpec(16, 512) and CodecSpec(16, 512).bytes_per_image() == 512 * 20
    for bad in ("opq16", "pq8x100", "opq0x10", ""):
        with pytest.raises(ValueError, match="stored_features"):
            CodecSpec.parse(bad)
    with pytest.raises(RetrievalError, match="unknown stored_features 'tiny'"):
        validate(IndexConfig(stored_features="tiny"))
    assert IndexConfig().stored_features == "compact"


def counted_trainings(monkeypatch) -> list:
    """The list each codec training appends to."""
    trained, real = [], codec_module._train_float
    monkeypatch.setattr(codec_module, "_train_float", lambda *args: trained.append(args[1:]) or real(*args))
    return trained


def test_a_codec_is_deterministic_reconstructs_and_survives_its_file(tmp_path, small_training, monkeypatch):
    samples = clustered(1000)
    codec = train_codec(samples, CodecSpec(4, 100))
    trained = counted_trainings(monkeypatch)
    assert codec.ident == train_codec(samples, CodecSpec(4, 100)).ident and len(trained) == 1  # trained again: the same codec
    codes = codec.encode(samples[:500])
    assert codes.shape == (500, 4) and codes.dtype == np.uint8
    error = np.linalg.norm(codec.decode(codes) - samples[:500], axis=1).mean()
    assert error < 0.5 * np.linalg.norm(samples[:500] - samples[500:1000], axis=1).mean()  # far nearer than another descriptor
    loaded = Codec.load(tmp_path / codec.save(tmp_path))
    assert loaded.ident == codec.ident and np.array_equal(loaded.decode(codes), codec.decode(codes))
    with pytest.raises(ValueError, match="too few"):
        train_codec(samples[:999], CodecSpec(4, 100))
    with pytest.raises(ValueError, match="do not divide"):
        train_codec(samples, CodecSpec(7, 100))
    bits = train_codec((samples > 0).astype(np.float32)[:10], CodecSpec(4, 100))  # binary: nothing to train
    assert bits.code_bytes == 0 and bits.keypoints == 100


def test_a_codec_trained_on_the_same_samples_is_remembered_within_a_benchmarks_trainings(small_training, monkeypatch):
    trained = counted_trainings(monkeypatch)
    samples = clustered(1000, seed=5)
    with trainings():
        first = train_codec(samples, CodecSpec(4, 100))
        first.rotation[:] = 0  # the caller's copy: the remembered one stays
        again = train_codec(samples.copy(), CodecSpec(4, 100))
        assert len(trained) == 1 and np.abs(again.rotation).sum() > 0 and again.ident == first.ident
        assert train_codec(samples, CodecSpec(4, 50)).keypoints == 50 and len(trained) == 1  # the keypoints kept are not trained
        train_codec(samples, CodecSpec(2, 100))
        train_codec(samples, CodecSpec(4, 100), seed=1)
    assert [t[0] for t in trained] == [4, 2, 4]
    train_codec(samples, CodecSpec(4, 100))  # outside: trained again
    assert len(trained) == 4


def test_compact_blobs_keep_the_best_keypoints_and_read_back(tmp_path, small_training):
    rng = np.random.default_rng(1)
    codec = train_codec(clustered(1000), CodecSpec(4, 100))
    store = FeatureStore(tmp_path)
    store.use_codec(codec)
    descriptors = clustered(300, seed=2)
    scores = rng.random(300).astype(np.float32)
    keypoints = (rng.random((300, 2)) * [639, 479]).astype(np.float32)
    given = Features(keypoints, scores, descriptors, (480, 640))
    returned = store.save("a" * 64, given)
    assert np.array_equal(returned.keypoints, keypoints) and len(returned) == 300  # the histogram is made of all of them
    loaded, extracted = store.load_counted("a" * 64, (480, 640))
    best = np.sort(np.argsort(-scores)[:100])
    assert extracted == 300 and len(loaded) == 100 and np.isnan(loaded.scores).all()
    assert np.abs(loaded.keypoints - keypoints[best]).max() <= 640 / POSITION_STEPS
    assert np.array_equal(loaded.descriptors, codec.decode(codec.encode(descriptors[best])))
    assert store.stored_bytes() == (1, HEADER.size + COMPACT_HEADER.size + 100 * (4 + 4))
    binary = Features(keypoints, scores, (descriptors > 0).astype(np.float32), (480, 640))  # bits stay bits
    store.save("b" * 64, binary)
    assert np.array_equal(store.descriptors("b" * 64), binary.descriptors[best])
    store.close()

    reader = FeatureStore(tmp_path, read_only=True)  # finds the codec by the blob's ident, once its file is there
    with pytest.raises(DamagedIndexError, match=f"{codec.file_name}: the codec of the stored features is missing"):
        reader.load("a" * 64, (480, 640))
    codec.save(tmp_path)
    assert np.array_equal(reader.load("a" * 64, (480, 640)).descriptors, loaded.descriptors)
    reader.close()
