"""The re-ranking threads: a shared one-BLAS-thread limit, candidates matched in order."""

from __future__ import annotations

import threading

from threadpoolctl import threadpool_info

from dalf_retrieval.threads import map_candidates, one_blas_thread


def _blas_threads() -> list[int]:
    """Threads of the BLAS libraries whose setting is the process's (pthreads builds, as
    numpy's: an OpenMP build's is each thread's own)."""
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas" and lib.get("threading_layer") == "pthreads"]


def test_candidates_are_matched_on_one_blas_thread_and_the_original_comes_back():
    original = _blas_threads()
    assert original, "no pthreads BLAS library loaded: nothing to check"
    inside = map_candidates(lambda _: _blas_threads(), range(8))
    assert all(n == 1 for threads in inside for n in threads)
    with one_blas_thread():  # nested in another block: the outer one's limit holds until it ends
        with one_blas_thread():
            pass
        assert all(n == 1 for n in _blas_threads())
    assert _blas_threads() == original


def test_candidates_are_produced_in_the_calling_thread_and_matched_in_order():
    producer = []

    def produce():
        for n in range(50):
            producer.append(threading.get_ident())
            yield n

    assert map_candidates(lambda n: n * n, produce()) == [n * n for n in range(50)]
    assert set(producer) == {threading.get_ident()}
