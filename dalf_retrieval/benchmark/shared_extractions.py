"""``SharedExtractions``: a feature method that extracts each image once per run, so that
the rows of one method that differ only in how the index stores or searches (stored
features, encodings) query with the very same features, and the extraction is paid once.

Results are keyed by the pixels and mask (their bytes' sha256) and the keypoints asked for.
Each remembers how long its extraction took, and a repeat adds that to ``replayed_seconds``:
the benchmark counts it into the query's time, so every row reports what a query costs
with its extraction, measured once."""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np

from dalf_model import Features

from ..methods import FeatureMethod


@dataclass
class _Memory:
    """What a method and its other-``top_k`` copies remember, and the time they replayed."""

    results: dict[tuple[str, str, int], tuple[Features, float]] = field(default_factory=dict)
    replayed_seconds: float = 0.0  # extraction time of the remembered results handed out again


class SharedExtractions:
    """``method``, remembering what it extracted (implements ``FeatureMethod``)."""

    def __init__(self, method: FeatureMethod, memory: _Memory | None = None) -> None:
        self.method = method
        self.name, self.engine_name, self.precision = method.name, method.engine_name, method.precision
        self.top_k, self.descriptor_dim, self.identity = method.top_k, method.descriptor_dim, method.identity
        self.memory = memory or _Memory()

    @property
    def config(self) -> str:
        return self.method.config

    @property
    def replayed_seconds(self) -> float:
        return self.memory.replayed_seconds

    def with_top_k(self, top_k: int) -> SharedExtractions:
        return self if top_k == self.top_k else SharedExtractions(self.method.with_top_k(top_k), self.memory)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        key = (_digest(image), "" if mask is None else _digest(mask), self.top_k)
        if key in self.memory.results:
            features, seconds = self.memory.results[key]
            self.memory.replayed_seconds += seconds
            return features
        start = time.perf_counter()
        features = self.method.extract(image, mask)
        self.memory.results[key] = (features, time.perf_counter() - start)
        return features


def replayed_seconds(method: FeatureMethod) -> float:
    """The extraction seconds ``method`` replayed so far (0 for a method that does not share)."""
    return method.replayed_seconds if isinstance(method, SharedExtractions) else 0.0


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes() + str(array.shape).encode()).hexdigest()
