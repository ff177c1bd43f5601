"""A bounded load test of the HTTP service: the real server (uvicorn, on a free port of
127.0.0.1 only), a number of concurrent clients posting query photos, and the errors,
latency percentiles and throughput they saw.

Run as ``dalf-retrieve bench-serve``. Bounded in count (``queries``) and in time
(``timeout``): whatever happens, it stops by itself. The query photos are indexed images
read back from their files, so every query has a true match in the index.
"""

from __future__ import annotations

import http.client
import json
import statistics
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dalf_model.cpu import cpu_info

from ..engine import IndexConfig, RetrievalEngine
from ..errors import RetrievalError
from ..rerank import DEFAULT_SHORTLIST
from ..samples import make_sample_collection

HOST = "127.0.0.1"  # never anything else: the load goes to this machine only
SAMPLE_SIZE = (640, 480)


@dataclass
class LoadReport:
    """What the clients saw."""

    clients: int
    workers: int
    sent: int
    latencies: list[float] = field(default_factory=list)  # seconds, of the queries answered 200
    errors: Counter = field(default_factory=Counter)  # "HTTP 503" / exception name -> count
    wall_seconds: float = 0.0
    images: int = 0  # in the index
    query_photos: str = ""  # what was sent

    @property
    def throughput(self) -> float:
        return len(self.latencies) / self.wall_seconds if self.wall_seconds else 0.0

    def percentile(self, share: float) -> float:
        if not self.latencies:
            return float("nan")
        ordered = sorted(self.latencies)
        return ordered[min(len(ordered) - 1, round(share * (len(ordered) - 1)))]


def sample_index(folder: Path, method=None) -> Path:
    """A small index of the built-in sample collection at 640 x 480 (18 photos)."""
    photos = folder / "photos"
    make_sample_collection(photos, size=SAMPLE_SIZE)
    engine = RetrievalEngine.create(folder / "index", IndexConfig(vocab_size=200, sample=10_000), method)
    try:
        engine.index_folder(photos)
    finally:
        engine.close()
    return folder / "index"


def query_photos(index_dir: Path, most: int = 32) -> tuple[list[tuple[str, bytes]], int]:
    """Up to ``most`` indexed files, spread over the index, as (name, bytes); and the
    number of images in the index."""
    engine = RetrievalEngine.open(index_dir)
    try:
        images = list(engine.images())
    finally:
        engine.close()
    if not images:
        raise RetrievalError(f"{index_dir}: the index has no images to query with")
    chosen = images[:: max(1, len(images) // most)][:most]
    photos = []
    for image in chosen:
        path = Path(image.absolute_path)
        try:
            photos.append((path.name, path.read_bytes()))
        except OSError:
            continue
    if not photos:
        raise RetrievalError(f"{index_dir}: none of the indexed files can be read to query with")
    return photos, len(images)


def _multipart(name: str, data: bytes) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"{name}\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()
    return head + data + f"\r\n--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def run_load(port: int, photos: list[tuple[str, bytes]], clients: int, queries: int, k: int, rerank: int,
             timeout: float, progress: Callable[[int, int], None] | None = None) -> LoadReport:
    """``queries`` POST /api/query from ``clients`` threads, each on its own keep-alive
    connection, cycling through ``photos``; stops early once ``timeout`` seconds passed."""
    report = LoadReport(clients, 0, 0)
    lock, counter = threading.Lock(), iter(range(queries))
    bodies = [_multipart(name, data) for name, data in photos]
    deadline = time.monotonic() + timeout

    def client() -> None:
        connection = http.client.HTTPConnection(HOST, port, timeout=max(5.0, timeout))
        try:
            while time.monotonic() < deadline:
                with lock:
                    number = next(counter, None)
                    if number is None:
                        return
                    report.sent += 1
                body, content_type = bodies[number % len(bodies)]
                start = time.perf_counter()
                try:
                    connection.request("POST", f"/api/query?k={k}&rerank={rerank}", body, {"Content-Type": content_type})
                    response = connection.getresponse()
                    payload = response.read()
                    ok = response.status == 200 and json.loads(payload).get("hits") is not None
                    outcome = None if ok else f"HTTP {response.status}"
                except (OSError, http.client.HTTPException, ValueError) as err:
                    outcome = type(err).__name__
                    connection.close()
                    connection = http.client.HTTPConnection(HOST, port, timeout=max(5.0, timeout))
                seconds = time.perf_counter() - start
                with lock:
                    if outcome is None:
                        report.latencies.append(seconds)
                    else:
                        report.errors[outcome] += 1
                    done = len(report.latencies) + sum(report.errors.values())
                if progress:
                    progress(done, queries)
        finally:
            connection.close()

    threads = [threading.Thread(target=client, name=f"load-client-{i}", daemon=True) for i in range(clients)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(max(0.0, deadline - time.monotonic()) + 30)
    report.wall_seconds = time.perf_counter() - start
    return report


def bench_serve(index_dir: Path | None, clients: int = 8, queries: int = 200, workers: int | None = None, k: int = 20,
                rerank: int = DEFAULT_SHORTLIST, timeout: float = 600.0, weights: Path | None = None,
                status: Callable[[str], None] | None = None) -> LoadReport:
    """Start the server on 127.0.0.1 on ``index_dir`` (default: a temporary sample index)
    with ``workers`` query workers (default: the server's choice for the index), warm it with
    one query, then run the load and stop it."""
    from ..server.run import ServerThread
    from ..server.service import RetrievalService
    from ..server.settings import ServerSettings

    if clients < 1 or queries < 1:
        raise RetrievalError(f"clients and queries must be at least 1, got {clients} and {queries}")
    say = status or (lambda message: None)
    with tempfile.TemporaryDirectory(prefix="dalf-bench-serve-") as scratch:
        settings = ServerSettings(index_dir or Path(scratch) / "index", host=HOST, port=0, read_only=True,
                                  workers=workers, weights=weights, max_pending=max(64, 2 * clients),
                                  thumbnail_dir=Path(scratch) / "thumbnails")
        service = None
        if index_dir is None:
            say(f"indexing the built-in sample photos at {SAMPLE_SIZE[0]}x{SAMPLE_SIZE[1]}...")
            service = RetrievalService(settings)  # loads the model once, for the index and the server
            sample_index(Path(scratch), service.method_for(service.index_config()))
        photos, images = query_photos(settings.index_dir)
        say("starting the server...")
        with ServerThread(settings, service) as server:
            run_load(server.port, photos[:1], 1, 1, k, rerank, timeout)  # warm-up: first-query costs are not load
            say(f"{queries} queries from {clients} clients...")
            report = run_load(server.port, photos, clients, queries, k, rerank, timeout,
                              lambda done, total: say(f"{done}/{total} queries answered"))
            report.workers = server.service.settings.workers
    report.images = images
    sizes = sorted({len(data) for _, data in photos})
    report.query_photos = f"{len(photos)} indexed photos ({sizes[0] // 1024}-{sizes[-1] // 1024} KiB files)"
    return report


def format_report(report: LoadReport, k: int, rerank: int) -> str:
    """The machine, the set-up, then errors, latency and throughput."""
    answered = len(report.latencies)
    errors = ", ".join(f"{count} {kind}" for kind, count in report.errors.most_common()) or "none"
    lines = [
        cpu_info().summary(),
        f"server: 127.0.0.1, {report.workers} query worker{'s' if report.workers != 1 else ''}; index of {report.images:,} images; "
        f"k={k}, rerank={rerank}; queries: {report.query_photos}",
        f"{report.sent} sent by {report.clients} client{'s' if report.clients != 1 else ''}, {answered} answered, errors: {errors}",
    ]
    if answered:
        lines.append(
            f"latency p50 {report.percentile(0.5):.3f} s, p95 {report.percentile(0.95):.3f} s, "
            f"max {max(report.latencies):.3f} s, mean {statistics.fmean(report.latencies):.3f} s; "
            f"throughput {report.throughput:.2f} queries/s over {report.wall_seconds:.1f} s"
        )
    return "\n".join(lines)
