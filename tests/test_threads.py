"""The re-ranking threads: a shared one-BLAS-thread limit, candidates matched in order."""

from __future__ import annotations

import threading

from threadpoolctl import threadpool_info

from dalf_retrieval.threads import map_candidates, one_blas_thread


def _blas_threads() -> list[int]:
    """Threads of the BLAS libraries whose setting is the process's (pthreads builds, as
    numpy's: an OpenMP build's is each thread's own)."""
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas" and lib.get("threading_layer") == "pthreads"]


def test_overlapping_blocks_in_several_threads_hold_one_thread_and_restore_the_original():
    original = _blas_threads()
    assert original, "no pthreads BLAS library loaded: nothing to check"
    inside, release, seen = threading.Barrier(3, timeout=30), threading.Event(), []

    def hold() -> None:
        with one_blas_thread():
            inside.wait()
            release.wait(30)
            seen.append(_blas_threads())  # the other thread may have left its block already

    workers = [threading.Thread(target=hold, daemon=True) for _ in range(2)]
    for worker in workers:
        worker.start()
    try:
        inside.wait()
        assert all(n == 1 for n in _blas_threads())
    finally:
        release.set()
        for worker in workers:
            worker.join(30)
    assert all(n == 1 for threads in seen for n in threads)
    assert _blas_threads() == original


def test_candidates_are_produced_in_the_calling_thread_and_matched_in_order():
    producer = []

    def produce():
        for n in range(50):
            producer.append(threading.get_ident())
            yield n

    assert map_candidates(lambda n: n * n, produce()) == [n * n for n in range(50)]
    assert set(producer) == {threading.get_ident()}
