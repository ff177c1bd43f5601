"""Pure pieces: even sampling, K-Means vocabulary, encodings, FAISS wrapper."""

from __future__ import annotations

import logging
from dataclasses import asdict

import faiss
import numpy as np
import pytest

from dalf_retrieval.index.bovw import encode, inverse_document_frequency
from dalf_retrieval.config import IndexConfig, config_from_info
from dalf_retrieval.errors import IncompatibleIndexError, VocabularyError
from dalf_retrieval.index.vector_index import VectorIndex, probed_lists, resolve_kind
from dalf_retrieval.index.vocabulary import Quantiser, sample_evenly, train_vocabulary


def unit_rows(n: int, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, 128)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_sample_evenly_takes_the_same_from_each_image():
    sets = [unit_rows(500, 1), unit_rows(50, 2), unit_rows(0, 3), unit_rows(800, 4)]
    sample = sample_evenly(sets, total=300, seed=0)
    assert len(sample) == 100 + 50 + 100  # 100 each, the small image gives all it has
    assert np.array_equal(sample, sample_evenly(sets, total=300, seed=0))
    assert sample_evenly([unit_rows(0)], 10).shape == (0, 128)


def test_vocabulary_errors_and_warnings(caplog):
    with pytest.raises(VocabularyError, match="only 20 descriptors for a vocabulary of 30 words"):
        train_vocabulary(unit_rows(20), 30)
    with caplog.at_level(logging.WARNING):
        centroids = train_vocabulary(unit_rows(60), 30)
    assert centroids.shape == (30, 128) and "descriptors per visual word" in caplog.text


def test_a_vocabulary_of_the_same_samples_is_trained_once_within_a_benchmarks_trainings(monkeypatch):
    from dalf_retrieval.benchmark.remembered import trainings
    from dalf_retrieval.index import vocabulary

    trained = []
    real = vocabulary._kmeans
    monkeypatch.setattr(vocabulary, "_kmeans", lambda *args: trained.append(args[1:]) or real(*args))
    samples = unit_rows(200) * 0.5
    train_vocabulary(samples, 8, seed=3)
    train_vocabulary(samples, 8, seed=3)
    assert trained == [(8, 3), (8, 3)]  # the engine keeps nothing across trainings
    with trainings():
        first = train_vocabulary(samples, 8, seed=3)
        first[:] = 0  # the caller's copy: the remembered one stays
        again = train_vocabulary(samples.copy(), 8, seed=3)
        assert len(trained) == 3 and np.abs(again).sum() > 0
        train_vocabulary(samples, 8, seed=4)
        train_vocabulary(samples[:-1], 8, seed=3)
    assert trained == [(8, 3)] * 3 + [(8, 4), (8, 3)]
    train_vocabulary(samples, 8, seed=3)  # the block is over: trained again
    assert len(trained) == 6


def test_quantiser_assigns_nearest_word():
    centroids = unit_rows(10)
    quantiser = Quantiser(centroids)
    noisy = centroids[[3, 3, 7]] + 0.01
    assert quantiser.words(noisy).tolist() == [3, 3, 7]
    assert quantiser.counts(noisy).tolist() == [0, 0, 0, 2, 0, 0, 0, 1, 0, 0]
    assert quantiser.counts(np.zeros((0, 128), np.float32)).sum() == 0


def test_encodings():
    counts = np.array([[2, 0, 1], [0, 0, 0], [1, 1, 0]], np.uint32)
    idf = inverse_document_frequency(counts)
    np.testing.assert_allclose(idf, np.log(np.array([4 / 3, 4 / 2, 4 / 2])), rtol=1e-6)
    paper = encode(counts, "paper")
    np.testing.assert_allclose(paper[0], np.array([2, 0, 1]) / np.sqrt(5), rtol=1e-6)
    assert not paper[1].any() and np.isfinite(paper).all()  # a zero histogram stays zero
    tfidf = encode(counts, "tfidf", idf)
    expected = np.array([2, 0, 1]) * idf
    np.testing.assert_allclose(tfidf[0], expected / np.linalg.norm(expected), rtol=1e-6)
    with pytest.raises(ValueError):
        encode(counts, "bm25")


def _built(kind: str, ids: np.ndarray, vectors: np.ndarray) -> VectorIndex:
    index = VectorIndex.exact(vectors.shape[1]) if kind == "exact" else VectorIndex.compressed(vectors, len(vectors))
    index.add(ids, vectors)
    return index


@pytest.mark.parametrize("kind", ["exact", "compressed"])
def test_vector_index(kind, tmp_path):
    vectors = encode(np.random.default_rng(0).integers(0, 5, size=(2000, 50)), "paper")
    ids = np.arange(1000, 3000)
    index = _built(kind, ids, vectors)
    scores, found = index.search(vectors[42], 5)
    assert found[0] == 1042 and scores[0] == pytest.approx(1.0, abs=0.02)  # compressed: 8-bit re-scoring
    assert np.all(np.diff(scores) <= 1e-6)
    index.remove(np.array([1042]))
    assert len(index) == 1999 and 1042 not in index.search(vectors[42], 5)[1]
    index.save(tmp_path / "v.faiss")
    loaded = VectorIndex.load(tmp_path / "v.faiss", index.removed)
    assert loaded.kind == kind and len(loaded) == 1999
    assert loaded.search(vectors[42], 5)[1].tolist() == index.search(vectors[42], 5)[1].tolist()
    loaded.keep_appends_apart()  # a reader's: compressed appends go to a second index
    loaded.add(np.array([5000]), vectors[42:43])
    assert loaded.search(vectors[42], 1)[1][0] == 5000 and len(loaded) == 2000
    loaded.remove(np.array([5000]))
    assert 5000 not in loaded.search(vectors[42], 5)[1] and len(loaded) == 1999  # removed from the appended part only
    empty = loaded.emptied()
    assert len(empty) == 0 and len(empty.search(vectors[0], 10)[1]) == 0
    empty.add(ids[:3], vectors[:3])
    found = empty.search(vectors[0], 10)[1]
    assert found[0] == 1000 and set(found) <= {1000, 1001, 1002}  # compressed: only the lists probed


def test_probed_lists_cover_enough_vectors():
    assert probed_lists(512, 100_000) == 256  # 50,000 of 100,000 vectors: half the lists
    assert probed_lists(2048, 10**6) == 128  # 10^6: a sixteenth already covers 62,500
    assert probed_lists(2048, 10**7) == 128 and probed_lists(64, 2_000) == 64  # floor; all of a small one
    index = VectorIndex.compressed(encode(np.random.default_rng(0).integers(0, 5, size=(2000, 50)), "paper"), 2000)
    ivf = faiss.extract_index_ivf(faiss.downcast_index(index.index.index))
    assert ivf.nprobe == ivf.nlist  # empty: tuned again as vectors arrive
    index.add(np.arange(2000), encode(np.random.default_rng(1).integers(0, 5, size=(2000, 50)), "paper"))
    assert ivf.nprobe == probed_lists(ivf.nlist, 2000)


def test_auto_kind():
    assert resolve_kind("auto", 10) == "exact" and resolve_kind("auto", 10**6) == "compressed"
    with pytest.raises(IncompatibleIndexError, match="records no search.*before the first release"):
        config_from_info({k: v for k, v in asdict(IndexConfig()).items() if k != "search"}, "idx")
    assert config_from_info({k: str(v) for k, v in asdict(IndexConfig()).items()}) == IndexConfig()
    assert resolve_kind("compressed", 100) == "exact"  # too few to train it
    with pytest.raises(ValueError):
        resolve_kind("ivf", 10)
