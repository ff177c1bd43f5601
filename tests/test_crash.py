"""Killing or interrupting 'dalf-retrieve index' mid-run leaves an index that opens,
answers queries, and resumes; queries run while another process indexes."""

from __future__ import annotations

import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dalf_retrieval.samples import make_sample_collection as make_collection
from dalf_retrieval.engine import RetrievalEngine
from dalf_retrieval.errors import VocabularyError

pytestmark = pytest.mark.slow


def index_command(db: Path, index_dir: Path) -> list[str]:
    return [sys.executable, "-m", "dalf_retrieval", "index", str(db), "--index-dir", str(index_dir),
            "--vocab-size", "40", "--sample", "2000", "--quiet"]


def committed_images(index_dir: Path) -> int:
    try:
        db = sqlite3.connect(f"file:{index_dir / 'index.sqlite'}?mode=ro", uri=True, timeout=5)
        try:
            return db.execute("select count(*) from images").fetchone()[0]
        finally:
            db.close()
    except sqlite3.Error:
        return 0


def run_until(db: Path, index_dir: Path, images: int, sig: int, during=None) -> int:
    """Start indexing, wait until ``images`` rows are committed, then send ``sig``."""
    process = subprocess.Popen(index_command(db, index_dir), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while committed_images(index_dir) < images:
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "indexing did not progress"
            if during is not None:
                during()
            time.sleep(0.05)
        process.send_signal(sig)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    return process.returncode


def test_kill_during_update_then_query_and_resume(extractor, tmp_path):
    db, index_dir = tmp_path / "db", tmp_path / "idx"
    make_collection(db)
    later = tmp_path / "later"
    later.mkdir()
    for folder in sorted(db.iterdir())[2:]:
        shutil.move(str(folder), later / folder.name)
    assert subprocess.run(index_command(db, index_dir), capture_output=True).returncode == 0
    for folder in sorted(later.iterdir()):
        shutil.move(str(folder), db / folder.name)

    query = db / "china_0" / "view1.png"
    answers = []

    def query_meanwhile():
        if not answers or time.monotonic() - answers[-1][0] > 1.0:
            engine = RetrievalEngine.open(index_dir, feature_method=extractor)
            answers.append((time.monotonic(), engine.query(query, k=3)[0].path))
            engine.close()

    code = run_until(db, index_dir, 9, signal.SIGKILL, during=query_meanwhile)
    assert code == -signal.SIGKILL
    assert answers and all(path == "china_0/view1.png" for _, path in answers)

    engine = RetrievalEngine.open(index_dir, feature_method=extractor)
    present = len(engine.store.images())
    assert 9 <= present < 18
    hits = engine.query(query, k=50)
    assert hits[0].path == "china_0/view1.png" and len(hits) == present
    engine.close()

    resumed = subprocess.run(index_command(db, index_dir), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{18 - present} indexed, {present} unchanged" in resumed.stdout
    engine = RetrievalEngine.open(index_dir, feature_method=extractor)
    assert len(engine.query(query, k=50)) == 18


def test_ctrl_c_during_first_build_then_resume(extractor, tmp_path):
    db, index_dir = tmp_path / "db", tmp_path / "idx"
    make_collection(db)
    code = run_until(db, index_dir, 3, signal.SIGINT)
    assert code == 130
    engine = RetrievalEngine.open(index_dir, feature_method=extractor)
    assert 3 <= len(engine.store.images()) < 18
    with pytest.raises(VocabularyError, match="no vocabulary yet"):
        engine.query(db / "china_0" / "view0.png")
    engine.close()
    resumed = subprocess.run(index_command(db, index_dir), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    engine = RetrievalEngine.open(index_dir, feature_method=extractor)
    assert engine.query(db / "china_0" / "view0.png", k=1)[0].path == "china_0/view0.png"
    assert not [p for p in index_dir.rglob("*.tmp*")]
