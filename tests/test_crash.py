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
    # the child's SIGINT as a terminal's would be, whatever this test process inherited
    process = subprocess.Popen(index_command(db, index_dir), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    try:
        while committed_images(index_dir) < images:
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "indexing did not progress"
            if during is not None:
                during()
            time.sleep(0.05)
        assert process.poll() is None, f"finished before the signal: {process.stdout.read().decode()}"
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


def test_sigkill_at_20_random_points_of_an_update(tmp_path):
    """An update (8 new images onto an index of 8, SIFT) killed at 20 random moments, from
    start-up to the last vector write: each time the index opens and answers, and the next
    run completes it without a duplicate row."""
    import numpy as np

    from dalf_retrieval.engine import IndexConfig

    db, base = tmp_path / "db", tmp_path / "base"
    make_collection(db / "old", objects_per_photo=2, views=2)
    engine = RetrievalEngine.create(base, IndexConfig(method="sift", vocab_size=10, sample=1000))
    engine.index_folder(db)
    engine.close()
    make_collection(db / "new", objects_per_photo=2, views=2, size=(320, 240))
    command = [sys.executable, "-m", "dalf_retrieval", "index", str(db), "--index-dir", "{index}", "--quiet"]

    def run(index_dir: Path, kill_after: float | None = None) -> float:
        args = [a.replace("{index}", str(index_dir)) for a in command]
        start = time.monotonic()
        process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if kill_after is None:
            assert process.wait(timeout=120) == 0, process.stderr.read().decode()
        else:
            time.sleep(kill_after)
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=60)
        return time.monotonic() - start

    duration = run(shutil.copytree(base, tmp_path / "timed"))
    query = db / "old" / "flower_0" / "view0.png"
    for point, delay in enumerate(np.random.default_rng(0).uniform(0, duration, 20)):
        index_dir = shutil.copytree(base, tmp_path / f"kill{point}")
        run(index_dir, float(delay))
        engine = RetrievalEngine.open(index_dir)  # opens, whatever the moment
        assert engine.query(query, k=1)[0].path == "old/flower_0/view0.png"
        engine.close()
        run(index_dir)  # resumes
        engine = RetrievalEngine.open(index_dir)
        keys = [r["path"] for r in engine.store.images()]
        assert len(keys) == len(set(keys)) == 16, f"killed after {delay:.2f} s of {duration:.2f}"
        engine.close()


def test_an_8000x6000_photo_under_an_8_gb_address_space_limit(tmp_path, weights_path):
    """The big photo is indexed downscaled (max_side), and every other image with it."""
    import resource

    import cv2

    db = tmp_path / "db"
    paths = make_collection(db, objects_per_photo=1, views=2)
    big = cv2.resize(cv2.imread(str(paths[0])), (8000, 6000), interpolation=cv2.INTER_CUBIC)
    (db / "big").mkdir()
    cv2.imwrite(str(db / "big" / "photo.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    del big

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))

    result = subprocess.run(
        [sys.executable, "-m", "dalf_retrieval", "index", str(db), "--index-dir", str(tmp_path / "idx"), "--quiet"],
        capture_output=True, text=True, preexec_fn=limit, timeout=600,
    )
    assert result.returncode == 0, result.stderr
    assert f"{len(paths) + 1} indexed, 0 unchanged, 0 skipped" in result.stdout
    engine = RetrievalEngine.open(tmp_path / "idx")
    row = next(r for r in engine.store.images() if r["path"] == "big/photo.jpg")
    assert (row["width"], row["height"]) == (8000, 6000) and row["n_keypoints"] > 0
    engine.close()
