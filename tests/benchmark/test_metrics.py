"""Accuracy@K and AUC on hand-computed cases."""

import numpy as np
import pytest

from dalf_retrieval.benchmark.metrics import accuracy_at_k, auc


def test_hand_computed_with_the_min_cap():
    hits = [[True, False, True], [False, False, False]]
    # query 0 has 2 relevant images: K=1: 1/1, K=2: 1/2, K=3: 2/2; query 1 has 1: always 0
    np.testing.assert_allclose(accuracy_at_k(hits, [2, 1], k_max=3), [0.5, 0.25, 0.5])


def test_single_relevant_found_first_is_perfect_at_every_k():
    hits = np.zeros((1, 20), bool)
    hits[0, 0] = True
    accuracies = accuracy_at_k(hits, [1])
    np.testing.assert_allclose(accuracies, np.ones(20))
    assert auc(accuracies) == pytest.approx(100.0)


def test_found_late_counts_from_that_k_on():
    hits = np.zeros((1, 5), bool)
    hits[0, 3] = True  # the only relevant image at rank 4
    np.testing.assert_allclose(accuracy_at_k(hits, [1], k_max=5), [0, 0, 0, 1, 1])
    assert auc(accuracy_at_k(hits, [1], k_max=5)) == pytest.approx(40.0)


def test_short_rankings_are_padded_and_bad_counts_refused():
    np.testing.assert_allclose(accuracy_at_k([[True]], [3], k_max=4), [1.0, 0.5, 1 / 3, 1 / 3])
    with pytest.raises(ValueError):
        accuracy_at_k([[True]], [0], k_max=2)


def test_mean_average_precision():
    from dalf_retrieval.benchmark.metrics import mean_average_precision

    perfect = np.array([[True, True, False, False]])
    assert mean_average_precision(perfect, [2], k_max=4) == pytest.approx(100.0)
    late = np.array([[False, True, False, True]])  # precisions 1/2 and 2/4 at the hits
    assert mean_average_precision(late, [2], k_max=4) == pytest.approx(50.0)
    missing = np.array([[True, False, False, False]])  # one of three relevant found
    assert mean_average_precision(missing, [3], k_max=4) == pytest.approx(100.0 / 3)
    with pytest.raises(ValueError):
        mean_average_precision(perfect, [0], k_max=4)
