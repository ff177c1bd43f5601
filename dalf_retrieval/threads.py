"""Threads for re-ranking: one BLAS thread per product, candidates matched side by side.

A candidate's products (1,024 x 384 x 128 for matching, 384 x 128 x 128 for decoding) are
too small to share between threads: on a 2-core machine with anything else running, two
threads wait for each other and a product took 10-25x longer than on one (2-core EPYC:
matching a pair 23.6 ms on two threads, 3.9 on one, another process busy). threadpoolctl
(already installed by scikit-learn) sets the BLAS libraries' threads. The cores are used
instead by matching several candidates at once (``map_candidates``): numpy's products and
reductions release the GIL, so a 100-candidate shortlist takes about 1 / cores the time.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import lru_cache
from typing import TypeVar

from threadpoolctl import ThreadpoolController

T = TypeVar("T")
R = TypeVar("R")
MAX_WORKERS = 8  # candidates matched at once, at most (and at most the cores this process may use)

_lock = threading.Lock()
_holders = 0  # blocks inside ``one_blas_thread``, in every thread
_limiter = None  # threadpoolctl's limiter while any is


@lru_cache(maxsize=1)
def _controller_for(modules: int) -> ThreadpoolController:
    return ThreadpoolController()  # the process's BLAS libraries: 1.6 ms to find


def _controller() -> ThreadpoolController:
    """The BLAS libraries loaded now: found again after an import (an extension module may
    bring its own BLAS, which a controller made before it would not limit)."""
    return _controller_for(len(sys.modules))


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block's BLAS calls on one thread. The limit is the process's, so blocks in
    several threads share it: the first sets it, the last restores the original (each
    setting and restoring its own would leave a block on two threads, or the process on one)."""
    global _holders, _limiter
    with _lock:
        if _holders == 0:
            _limiter = _controller().limit(limits=1, user_api="blas")
        _holders += 1
    try:
        yield
    finally:
        with _lock:
            _holders -= 1
            if _holders == 0:
                _limiter.restore_original_limits()
                _limiter = None


@lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return ThreadPoolExecutor(max(1, min(MAX_WORKERS, cores)), thread_name_prefix="dalf-match")


def _forget_after_fork() -> None:
    """A forked child has none of the parent's threads: a fresh pool and no limit held."""
    global _lock, _holders, _limiter
    _lock, _holders, _limiter = threading.Lock(), 0, None
    _pool.cache_clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_after_fork)


def map_candidates(match: Callable[[T], R], candidates: Iterable[T]) -> list[R]:
    """``match`` of each candidate, in order, run on the shared worker threads (one BLAS
    thread each). ``candidates`` is consumed in the calling thread (it may read a database
    connection that belongs to it), each handed over as soon as it is produced."""
    with one_blas_thread():
        return list(_pool().map(match, candidates))
