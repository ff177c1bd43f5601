"""The one way the tuning times its candidates: each run once to warm up, then ``rounds``
times interleaved with the others (a noisy moment hits them all alike), the fastest counting."""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable
from typing import TypeVar

Key = TypeVar("Key", bound=Hashable)


def fastest_seconds(candidates: dict[Key, Callable[[], object]], rounds: int) -> dict[Key, float]:
    """The minimum over ``rounds`` timed calls of each candidate, after one untimed call each."""
    best = {key: float("inf") for key in candidates}
    for round_ in range(rounds + 1):
        for key, run in candidates.items():
            start = time.perf_counter()
            run()
            seconds = time.perf_counter() - start
            if round_ > 0:
                best[key] = min(best[key], seconds)
    return best
