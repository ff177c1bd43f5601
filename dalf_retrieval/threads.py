"""One BLAS thread for the small matrix products of re-ranking.

A candidate's products (1,024 x 384 x 128 for matching, 384 x 128 x 128 for decoding) are
too small to share between threads: on a 2-core machine with anything else running, two
threads wait for each other and a product took 10-25x longer than on one (2-core EPYC:
matching a pair 23.6 ms on two threads, 3.9 on one, another process busy). threadpoolctl
(already installed by scikit-learn) sets the BLAS libraries' threads for one block."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache

from threadpoolctl import ThreadpoolController


@lru_cache(maxsize=1)
def _controller() -> ThreadpoolController:
    return ThreadpoolController()  # the process's BLAS libraries, found once


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block's BLAS calls on one thread."""
    with _controller().limit(limits=1, user_api="blas"):
        yield
