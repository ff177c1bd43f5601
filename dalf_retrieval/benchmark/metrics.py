"""Retrieval metrics of the DALF paper (supplementary, section 1).

Accuracy@K = (relevant images among the top K) / min(K, number of relevant images), averaged
over queries; AUC = the mean of Accuracy@K over K = 1..K_max, in percent.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

K_MAX = 20


def _checked(hits: np.ndarray, relevant_counts: Sequence[int], k_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Q x k_max bool hits (cut or padded with False) and the relevant counts as floats."""
    hits = np.asarray(hits, bool)[:, :k_max]
    if hits.shape[1] < k_max:
        hits = np.pad(hits, ((0, 0), (0, k_max - hits.shape[1])))
    counts = np.asarray(relevant_counts, np.float64)
    if (counts < 1).any():
        raise ValueError("every query needs at least one relevant image")
    return hits, counts


def accuracy_at_k(hits: np.ndarray, relevant_counts: Sequence[int], k_max: int = K_MAX) -> np.ndarray:
    """Mean Accuracy@K for K = 1..k_max, as fractions.

    Args:
        hits: Q x k_max bool, ``hits[q, r]`` = the result at rank r + 1 of query q is relevant
            (pad with False where fewer results exist).
        relevant_counts: number of relevant database images per query (each >= 1).
    """
    hits, counts = _checked(hits, relevant_counts, k_max)
    found = np.cumsum(hits, axis=1)  # Q x K: relevant within the top K
    ks = np.arange(1, k_max + 1)
    return (found / np.minimum(ks[None, :], counts[:, None])).mean(axis=0)


def auc(accuracies: np.ndarray) -> float:
    """Normalised area under the Accuracy@K curve, in percent."""
    return float(100.0 * np.mean(accuracies))


def mean_average_precision(hits: np.ndarray, relevant_counts: Sequence[int], k_max: int = K_MAX) -> float:
    """mAP@k_max in percent: per query, the precision at each rank holding a relevant image,
    summed over the top k_max and divided by min(k_max, number of relevant images)."""
    hits, counts = _checked(hits, relevant_counts, k_max)
    precision = np.cumsum(hits, axis=1) / np.arange(1, k_max + 1)[None, :]
    average = (precision * hits).sum(axis=1) / np.minimum(counts, k_max)
    return float(100.0 * average.mean())
