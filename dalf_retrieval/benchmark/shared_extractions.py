"""``SharedExtractions``: a feature method that extracts each image once per run, so that
the rows of one method that differ only in how the index stores or searches (stored
features, encodings) query with the very same features, and the extraction is paid once.

Results are keyed by the pixels and mask (their bytes' sha256) and the keypoints asked for;
the rows after the first therefore time their queries without the extraction, which the
benchmark's tables say."""

from __future__ import annotations

import hashlib

import numpy as np

from dalf_model import Features

from ..methods import FeatureMethod


class SharedExtractions:
    """``method``, remembering what it extracted (implements ``FeatureMethod``)."""

    def __init__(self, method: FeatureMethod, remembered: dict | None = None) -> None:
        self.method = method
        self.name, self.engine_name, self.precision = method.name, method.engine_name, method.precision
        self.top_k, self.descriptor_dim, self.identity = method.top_k, method.descriptor_dim, method.identity
        self.remembered: dict[tuple[str, str, int], Features] = {} if remembered is None else remembered

    @property
    def config(self) -> str:
        return self.method.config

    def with_top_k(self, top_k: int) -> SharedExtractions:
        return self if top_k == self.top_k else SharedExtractions(self.method.with_top_k(top_k), self.remembered)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        key = (_digest(image), "" if mask is None else _digest(mask), self.top_k)
        if key not in self.remembered:
            self.remembered[key] = self.method.extract(image, mask)
        return self.remembered[key]


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes() + str(array.shape).encode()).hexdigest()
