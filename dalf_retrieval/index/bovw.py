"""Bag-of-Visual-Words encodings of word histograms.

- ``paper``: raw counts, L2-normalised (the DALF paper's retrieval application);
- ``tfidf``: counts weighted by ``idf = log((1 + N) / (1 + df))``, L2-normalised;
- ``sqrt-tfidf``: square roots of the counts weighted by idf, L2-normalised. The power law
  damps bursts (a repeated texture firing one word many times), so one pattern cannot
  outvote the rest of the image; measured best with a large vocabulary (docs/how-it-works.md).
A zero histogram stays a zero vector (never NaN).
"""

from __future__ import annotations

import numpy as np

from ..config import ENCODINGS  # noqa: F401  (re-exported)



def inverse_document_frequency(counts: np.ndarray) -> np.ndarray:
    """idf per word over the rows of an (images x words) count matrix."""
    return idf_from_frequency((counts > 0).sum(axis=0), len(counts))


def idf_from_frequency(frequency: np.ndarray, documents: int) -> np.ndarray:
    """idf per word from the number of ``documents`` each word occurs in (``frequency``)."""
    return np.log((1.0 + documents) / (1.0 + frequency)).astype(np.float32)


def l2_normalise(vectors: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.divide(vectors, norms, out=np.zeros_like(vectors), where=norms > 0)


def encode(counts: np.ndarray, encoding: str, idf: np.ndarray | None = None) -> np.ndarray:
    """(n x words) counts -> (n x words) float32 unit vectors for inner-product search."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}")
    vectors = np.atleast_2d(counts).astype(np.float32)
    if encoding == "sqrt-tfidf":
        vectors = np.sqrt(vectors)
    if encoding in ("tfidf", "sqrt-tfidf"):
        vectors = vectors * idf
    return np.ascontiguousarray(l2_normalise(vectors))
