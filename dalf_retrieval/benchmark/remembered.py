"""``Remembered``: the last few results of a deterministic training, by a digest of its
inputs, so that the indexes one benchmark run builds from the same features train once
(``trainings`` installs them for the run through ``index.training``).

Why: the benchmark builds one index per encoding (and per stored-features setting) from
the very same features; each used to train the same K-Means vocabulary (10-20 s on 2
cores) and the same OPQ codec of its re-ranking data (a third of a make-dataset run). A
digest of the training samples costs a hundredth of that. Kept here, not in the engine: an
index in use never trains twice from the same samples."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Generic, TypeVar

import numpy as np

from ..index.training import remembering

T = TypeVar("T")


def digest(samples: np.ndarray, *settings: object) -> str:
    """sha256 of the samples' bytes and shape and of the settings the training takes."""
    samples = np.ascontiguousarray(samples)
    return hashlib.sha256(samples.tobytes() + repr((samples.shape, samples.dtype.str, settings)).encode()).hexdigest()


class Remembered(Generic[T]):
    """The last ``size`` results by key; ``copy`` hands each caller its own."""

    def __init__(self, size: int, copy: Callable[[T], T]) -> None:
        self.size, self.copy = size, copy
        self._results: OrderedDict[str, T] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str, make: Callable[[], T]) -> T:
        """The result remembered for ``key``, else ``make()``'s, remembered (made outside the
        lock: two threads may both make one, never wait on each other)."""
        with self._lock:
            if key in self._results:
                self._results.move_to_end(key)
                return self.copy(self._results[key])
        result = make()
        with self._lock:
            self._results[key] = self.copy(result)
            while len(self._results) > self.size:
                self._results.popitem(last=False)
        return result


def _copied(result):
    return tuple(a.copy() for a in result) if isinstance(result, tuple) else np.copy(result)


@contextmanager
def trainings(size: int = 4) -> Iterator[None]:
    """Within the block, the last ``size`` vocabularies and codecs trained are remembered (by
    a digest of their samples and settings) and handed out again, each caller its own copy."""
    kept = {what: Remembered(size, _copied) for what in ("vocabulary", "codec")}

    def memo(what: str, samples: np.ndarray, settings: tuple, train: Callable[[], T]) -> T:
        return kept[what].get(digest(samples, *settings), train)

    with remembering(memo):
        yield
