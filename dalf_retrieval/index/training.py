"""What an index trains (its vocabulary, its codec) goes through ``trained``: by default
trained each time; a caller that builds many indexes from the same features (the benchmark,
``benchmark.remembered``) may install a memo for the extent of a ``with`` block, so that
they train once. The memo is the caller's, not the engine's: an index in use never keeps
trainings across calls."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import TypeVar

import numpy as np

T = TypeVar("T")
Memo = Callable[[str, np.ndarray, tuple, Callable[[], T]], T]  # (what, samples, settings, train) -> the trained result

_memo: ContextVar[Memo | None] = ContextVar("dalf_training_memo", default=None)


def trained(what: str, samples: np.ndarray, settings: tuple, train: Callable[[], T]) -> T:
    """``train()``'s result for ``what`` ("vocabulary", "codec") trained on ``samples`` with
    ``settings``: through the memo installed (``remembering``), else trained now."""
    memo = _memo.get()
    return train() if memo is None else memo(what, samples, settings, train)


@contextmanager
def remembering(memo: Memo) -> Iterator[None]:
    """Within the block (this thread or task), trainings go through ``memo``."""
    token = _memo.set(memo)
    try:
        yield
    finally:
        _memo.reset(token)
