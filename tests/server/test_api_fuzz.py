"""The live server against schemathesis, a fuzzer that reads ``/openapi.json``: no request it
generates may get a server error, an undocumented status code or a response off the schema."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request

import pytest

from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.samples import make_sample_collection

pytestmark = pytest.mark.slow  # a live server fuzzed for some ten seconds

# Per operation, in the fuzzing and stateful phases (the coverage phase sends all its boundary
# cases whatever this says). 10 get every status code from every operation that 25 did (each
# method's 405, the 404s and 422s, a removal's 200, the uploads' 400 and 415: the runs' HAR
# reports compared) in two thirds of the time.
EXAMPLES = 10
# Every check but one: "positive_data_acceptance" wants any request the schema allows to
# succeed, but a schema cannot say "the bytes of a decodable photograph", so a generated
# upload is rightly refused with 400/415.
SKIPPED_CHECKS = "positive_data_acceptance"
# One worker: two are two threads in schemathesis's process, and hypothesis parses source
# (ast.parse, to describe its strategies) in both at once, which CPython 3.11's AST
# constructor does not survive: "SystemError: AST constructor recursion depth mismatch"
# failed 2 runs of about 20 here (python/cpython#106905).
WORKERS = 1


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def live_server(tmp_path):
    photos, index_dir = tmp_path / "photos", tmp_path / "index"
    make_sample_collection(photos, objects_per_photo=2, views=1)
    with RetrievalEngine.create(index_dir, IndexConfig(method="orb", vocab_size=10, sample=1000)) as engine:
        engine.index_folder(photos)
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "dalf_retrieval", "serve", "--index-dir", str(index_dir), "--collection", str(photos),
         "--port", str(port), "--thumbnail-dir", str(tmp_path / "thumbnails")],
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "server.log", "w"))
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(120):
            try:
                urllib.request.urlopen(url + "/healthz", timeout=1)
                break
            except OSError:
                time.sleep(0.5)
        else:
            pytest.fail("the server did not start: " + (tmp_path / "server.log").read_text()[-2000:])
        yield url, tmp_path / "server.log"
    finally:
        server.terminate()
        server.wait(30)


@pytest.mark.skipif(shutil.which("schemathesis") is None, reason="schemathesis is not installed (pip install -e '.[test]')")
def test_schemathesis_finds_no_server_error_and_no_undocumented_status(live_server, tmp_path):
    url, log = live_server
    run = subprocess.run(
        ["schemathesis", "run", f"{url}/openapi.json", "--checks", "all", "--exclude-checks", SKIPPED_CHECKS,
         "--max-examples", str(EXAMPLES), "--seed", "1", "--workers", str(WORKERS), "--request-timeout", "60",
         "--report-dir", str(tmp_path / "report")],
        capture_output=True, text=True, timeout=900, env={**os.environ, "NO_COLOR": "1"})
    summary = run.stdout[-6000:]
    assert run.returncode == 0, summary
    assert "Traceback" not in log.read_text() and "internal error" not in log.read_text()
