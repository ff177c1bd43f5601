"""Pure pieces: even sampling, K-Means vocabulary, encodings, FAISS wrapper."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from dalf_retrieval.bovw import encode, inverse_document_frequency
from dalf_retrieval.errors import VocabularyError
from dalf_retrieval.vector_index import VectorIndex, resolve_kind
from dalf_retrieval.vocabulary import Quantiser, sample_evenly, train_vocabulary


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


@pytest.mark.parametrize("kind", ["exact", "hnsw"])
def test_vector_index(kind, tmp_path):
    vectors = encode(np.random.default_rng(0).integers(0, 5, size=(500, 50)), "paper")
    ids = np.arange(1000, 1500)
    index = VectorIndex.build(ids, vectors, kind)
    scores, found = index.search(vectors[42], 5)
    assert found[0] == 1042 and scores[0] == pytest.approx(1.0, abs=1e-5)
    assert np.all(np.diff(scores) <= 1e-6)
    index.save(tmp_path / "v.faiss")
    loaded = VectorIndex.load(tmp_path / "v.faiss")
    assert loaded.kind == kind and len(loaded) == 500
    assert loaded.search(vectors[42], 5)[1].tolist() == found.tolist()
    scores, found = VectorIndex.build(ids[:3], vectors[:3], kind).search(vectors[0], 10)
    assert len(found) == 3 and (found >= 0).all()
    assert len(VectorIndex.build(ids[:0], vectors[:0], kind).search(vectors[0], 10)[1]) == 0


def test_auto_kind():
    assert resolve_kind("auto", 10) == "exact" and resolve_kind("auto", 10**6) == "hnsw"
    with pytest.raises(ValueError):
        resolve_kind("ivf", 10)
