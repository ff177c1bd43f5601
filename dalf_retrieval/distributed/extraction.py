"""Indexing with the decoding and extraction on Ray, feeding the engine's single writer.

``index_folder_on_ray`` does what ``RetrievalEngine.index_folder`` does, with a pool of Ray
actors (one feature method each, built once, a batch of image files per call) reading and
extracting the images, on a local Ray instance or on a cluster. This process stays the one
writer: it holds the engine, scans the folder, sends only the images that need work, and
commits each batch through ``engine.add_features`` as it comes back, in scan order, and
brings the vocabulary and vectors up to date once at the end, so the index is the one the
plain path builds (the same rows, ids, vocabulary and histograms).
A crash of this process keeps every committed image and a rerun resumes; a worker that dies
is restarted by Ray and its batches are redone, and nothing is committed twice since the
writer skips unchanged files. Ray is started or joined by ``session``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from dalf_model import DALFError, Features
from dalf_model.image_io import load_image

from ..engine import RetrievalEngine
from ..errors import IncompatibleIndexError, RetrievalError
from ..ingest import EXTRACTION_ERRORS, Faults, Skipped, skipped
from ..methods import bounded_features, make_method
from ..results import AddReport, Progress
from ..scan import ImageEntry, shown_name
from .session import first_line, import_ray, ray_session

BATCH_SIZE = 4  # images per call to a worker: few round trips, little redone when one dies
QUEUED_PER_WORKER = 2  # batches waiting on each worker, so that it never waits for the writer
MAX_RESTARTS = 3  # a worker that dies (killed, out of memory, node lost) is restarted this often
FORWARDED_ENV = ("DALF_WEIGHTS", "DALF_CACHE_DIR")  # where workers find the weights and CPU tuning


class Extractor:
    """A Ray worker: the index's feature method, built once, extracting image files exactly
    as the engine does (``load_image`` then ``bounded_features``)."""

    def __init__(
        self, method: str, top_k: int, precision: str, mask_margin: int, max_side: int, border_margin: int, threads: int,
        weights: str | None = None,
    ) -> None:
        if method == "dalf":  # before it loads: the network's CPU tuning is per thread count
            import torch  # here: OpenCV's methods, and the shards' actors (``shard``), need no PyTorch

            torch.set_num_threads(threads)
        self.mask_margin, self.max_side, self.border_margin = mask_margin, max_side, border_margin
        self.method, self.failure = None, None
        try:
            self.method = make_method(method, top_k, precision, weights)
        except DALFError as err:  # e.g. no weights on this node: reported by describe(), no restarts
            self.failure = str(err)

    def describe(self) -> tuple[str, str | None, str | None]:
        """(this node's address, the method's identity, why the method could not be built)."""
        import ray

        return ray.util.get_node_ip_address(), None if self.method is None else self.method.identity, self.failure

    def extract(self, jobs: list[tuple[str, str | None]]) -> list[Features | Skipped]:
        """For each (image path, mask path): its features, or why it is skipped."""
        results: list[Features | Skipped] = []
        for path, mask in jobs:
            try:
                results.append(bounded_features(
                    self.method, load_image(path), mask, self.mask_margin, self.max_side, self.border_margin,
                ))
            except EXTRACTION_ERRORS as err:
                results.append(skipped(err, path))
        return results


def index_folder_on_ray(
    engine: RetrievalEngine,
    folder: str | os.PathLike,
    address: str | None = None,
    prune: bool = True,
    progress: Progress | None = None,
    workers: int | None = None,
    threads: int = 1,
    batch_size: int = BATCH_SIZE,
    exclude: Sequence[str] = (),
    include_removed: bool = False,
) -> AddReport:
    """Index every image under ``folder`` as ``engine.index_folder`` does (the same files
    left out: ``exclude`` globs, and files removed on purpose unless ``include_removed``),
    extracting on Ray.

    ``address``: None uses the Ray instance this process has initialised already, else starts
    a local one (shut down at the end); "host:port" (or "auto") joins that cluster, whose
    nodes must read ``folder`` at the same path. ``workers`` actors (default: one per
    ``threads`` available CPUs) each run ``threads`` torch threads; features equal the plain
    path's bit for bit where the thread counts are equal, and differ by float rounding else.
    The workers load the DALF checkpoint ``engine.weights`` where set (a path every node
    reads), else resolve it as ``load_dalf`` does.
    """
    ray = import_ray()
    for name, value in (("threads", threads), ("batch_size", batch_size), ("workers", 1 if workers is None else workers)):
        if value < 1:
            raise RetrievalError(f"{name} must be at least 1, got {value}")
    if engine.read_only:
        raise RetrievalError(f"{engine.directory}: opened read-only")
    scan = engine.scan_folder(folder, exclude, include_removed)
    root, entries = scan.root, scan.entries
    removed = engine.prune(scan, save=False) if prune else []  # the vectors: at the end, below
    todo = engine.pending(entries, root)
    waiting = {e.key for e in todo}
    report = AddReport([], [e.key for e in entries if e.key not in waiting], {}, removed, scan.excluded)
    if progress and report.unchanged:
        progress(len(report.unchanged), len(entries), report.unchanged[-1])
    if todo:  # else Ray is not even started
        batches = [todo[i : i + batch_size] for i in range(0, len(todo), batch_size)]
        with ray_session(ray, address, None if workers is None else workers * threads):
            with _workers(ray, engine, _worker_count(ray, workers, threads, len(batches)), threads) as pool:
                _commit_all(engine, root, _extracted(ray, pool, batches), report, progress, len(entries))
    # the vocabulary and vectors once, after the last image, as the plain path's one call does
    # (a run cut short leaves them to the next run, as the plain path does)
    engine.finish(progress)
    return report


def _worker_count(ray, workers: int | None, threads: int, batches: int) -> int:
    """``workers`` (default: one per ``threads`` free CPUs), no more than there are batches;
    refused where the cluster has too few CPUs for them ever to start."""
    total, need = int(ray.cluster_resources().get("CPU", 0)), (workers or 1) * threads
    if need > total:
        raise RetrievalError(f"the Ray cluster has {total} CPUs, fewer than the {need} its workers would take ({threads} threads each)")
    return min(batches, workers or max(1, int(ray.available_resources().get("CPU", 0)) // threads))


@contextlib.contextmanager
def _workers(ray, engine: RetrievalEngine, count: int, threads: int) -> Iterator[list]:
    """``count`` extraction actors with the index's method, checked to be the index's;
    stopped afterwards, so that their CPUs are free again at once."""
    config = engine.config
    env = {"OMP_NUM_THREADS": str(threads)}
    env.update({k: os.path.abspath(os.path.expanduser(os.environ[k])) for k in FORWARDED_ENV if os.environ.get(k)})
    actor = ray.remote(Extractor).options(
        num_cpus=threads, max_restarts=MAX_RESTARTS, max_task_retries=-1, runtime_env={"env_vars": env}
    )
    weights = None if engine.weights is None else os.path.abspath(os.path.expanduser(engine.weights))
    args = (config.method, config.top_k, config.precision, config.mask_margin, config.max_side, config.border_margin, threads, weights)
    pool = [actor.remote(*args)]
    try:
        # the first one alone: on a new machine it measures the CPU tuning the others then read
        described = [ray.get(pool[0].describe.remote())]
        pool += [actor.remote(*args) for _ in range(count - 1)]
        described += ray.get([worker.describe.remote() for worker in pool[1:]])
        expected = engine.built_with()
        for node, identity, failure in described:
            if failure is not None:
                raise RetrievalError(f"Ray worker on {node}: {failure}")
            if identity != expected:
                raise IncompatibleIndexError(
                    f"{engine.directory}: built with {config.method} {expected[:12]}..., the Ray worker on {node} has "
                    f"{identity[:12]}...; install the same everywhere"
                )
        yield pool
    finally:
        for worker in pool:
            ray.kill(worker)


def _extracted(ray, pool: list, batches: list[list[ImageEntry]]) -> Iterator[tuple[list[ImageEntry], list[Features | Skipped]]]:
    """Each batch with its results, in the order of ``batches``, while every worker keeps up
    to ``QUEUED_PER_WORKER`` batches queued; batches that finish early wait for the earlier
    ones, at most a few per worker, so that commits follow the scan order."""
    window = 2 * QUEUED_PER_WORKER * len(pool)
    load = [0] * len(pool)
    running: dict = {}  # object ref -> (batch number, worker number)
    finished: dict[int, list[Features | Skipped]] = {}
    submitted = delivered = 0
    while delivered < len(batches):
        while submitted < len(batches) and submitted - delivered < window:
            worker = min(range(len(pool)), key=load.__getitem__)
            if load[worker] >= QUEUED_PER_WORKER:
                break
            jobs = [(str(e.path), None if e.mask is None else str(e.mask)) for e in batches[submitted]]
            running[pool[worker].extract.remote(jobs)] = (submitted, worker)
            load[worker] += 1
            submitted += 1
        (ready,), _ = ray.wait(list(running), num_returns=1)
        number, worker = running.pop(ready)
        load[worker] -= 1
        try:
            finished[number] = ray.get(ready)
        except ray.exceptions.RayActorError as err:
            detail = first_line(err)
            raise RetrievalError(
                f"{batches[number][0].path}: the Ray worker extracting it or the {len(batches[number]) - 1} images "
                f"after it died once more after {MAX_RESTARTS} restarts ({detail[:200]}); the images indexed before "
                "are kept, and the next run goes on from there"
            ) from None
        while delivered in finished:
            yield batches[delivered], finished.pop(delivered)
            delivered += 1


def _commit_all(
    engine: RetrievalEngine, root: Path, extracted: Iterator[tuple[list[ImageEntry], list[Features | Skipped]]],
    report: AddReport, progress: Progress | None, total: int,
) -> None:
    """Commit batches as they come, each image on its own as the plain path does, leaving
    the vocabulary and vectors for the end of the run."""
    done, faults = len(report.unchanged), Faults()
    for batch, results in extracted:
        features = {e.key: r for e, r in zip(batch, results) if isinstance(r, Features)}
        left_out = {shown_name(e.key): r.reason for e, r in zip(batch, results) if isinstance(r, Skipped)}
        part = engine.add_features([e for e in batch if e.key in features], features, root, finish=False)
        engine.record_skipped(left_out, root)
        report.extend(part)
        report.skipped.update(left_out)
        for result in results:  # counted as the plain path counts them, in the images' order
            if isinstance(result, Features):
                faults.extracted()
            else:
                faults.failed(result)
        done += len(batch)
        if progress:
            progress(done, total, shown_name(batch[-1].key))
