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

from forked_command import ForkedCommand

from dalf_retrieval.samples import make_sample_collection as make_collection
from dalf_retrieval.engine import RetrievalEngine
from dalf_retrieval.errors import VocabularyError

pytestmark = pytest.mark.slow


# the kill points, in the order an update meets them (``forked_command.knobs``)
KILL_POINTS = [("extraction", 5), ("rows", 1), ("vocabulary", 1), ("vectors", 1), ("links", 1)]
PACE = 0.3  # s an image: SIFT then commits a batch of an image or two, as DALF does


def run(output: Path, *args: str, kill: tuple[str, int] = ("none", 0)) -> ForkedCommand:
    """``dalf-retrieve args`` in a forked child, to its end (or its kill point)."""
    command = ForkedCommand(output, *args, kill=kill)
    if command.wait(120) is None:
        command.kill()
        raise AssertionError(f"dalf-retrieve {' '.join(args)} did not finish in two minutes: {command.stderr}")
    return command


def index_args(db: Path, index_dir: Path) -> tuple[str, ...]:
    return ("index", str(db), "--index-dir", str(index_dir), "--method", "sift", "--vocab-size", "40", "--sample", "2000", "--quiet")


def indexed(index_dir: Path, columns: str = "path") -> list[tuple]:
    """Columns of the committed image rows, read from the database as another process would."""
    try:
        db = sqlite3.connect(f"file:{index_dir / 'index.sqlite'}?mode=ro", uri=True, timeout=5)
        try:
            return db.execute(f"select {columns} from images order by id").fetchall()
        finally:
            db.close()
    except sqlite3.Error:
        return []


def committed_images(index_dir: Path) -> int:
    return len(indexed(index_dir))


def best(engine: RetrievalEngine, image: Path, k: int) -> list:
    """The hits of a query, best first."""
    result = engine.query(image, k=k)
    return list(getattr(result, "hits", result))  # a QueryResult's, or the list an older engine returns


def run_until(db: Path, index_dir: Path, images: int, sig: int, output: Path, during=None) -> int:
    """Start indexing, wait until ``images`` rows are committed, then send ``sig``."""
    child = ForkedCommand(output, *index_args(db, index_dir), pace=PACE)
    deadline = time.monotonic() + 120
    try:
        while committed_images(index_dir) < images:
            assert child.returncode is None, child.stderr
            assert time.monotonic() < deadline, "indexing did not progress"
            if during is not None:
                during()
            time.sleep(0.05)
        assert child.returncode is None, f"finished before the signal: {child.stdout}"
        child.send_signal(sig)
        child.wait(timeout=60)
    finally:
        if child.returncode is None:
            child.kill()
    return child.returncode


def test_kill_during_update_then_query_and_resume(tmp_path):
    db, index_dir = tmp_path / "db", tmp_path / "idx"
    make_collection(db)
    later = tmp_path / "later"
    later.mkdir()
    for folder in sorted(db.iterdir())[2:]:
        shutil.move(str(folder), later / folder.name)
    first = run(tmp_path / "first", *index_args(db, index_dir))
    assert first.returncode == 0, first.stderr
    for folder in sorted(later.iterdir()):
        shutil.move(str(folder), db / folder.name)

    query = db / "china_0" / "view1.png"
    answers = []

    def query_meanwhile():
        if not answers or time.monotonic() - answers[-1][0] > 0.2:
            before = committed_images(index_dir)
            engine = RetrievalEngine.open(index_dir)
            answers.append((time.monotonic(), best(engine, query, 3)[0].path, {before, committed_images(index_dir)}))
            engine.close()

    code = run_until(db, index_dir, 9, signal.SIGKILL, tmp_path / "killed", during=query_meanwhile)
    assert code == -signal.SIGKILL
    assert answers and all(path == "china_0/view1.png" for _, path, _ in answers)
    assert len(set().union(*(seen for _, _, seen in answers))) > 1  # the queries ran while images were being committed

    engine = RetrievalEngine.open(index_dir)
    present = committed_images(index_dir)
    assert 9 <= present < 18
    hits = best(engine, query, 50)
    assert hits[0].path == "china_0/view1.png" and len(hits) == present
    engine.close()

    resumed = run(tmp_path / "resumed", *index_args(db, index_dir))
    assert resumed.returncode == 0, resumed.stderr
    assert f"{18 - present} indexed, {present} unchanged" in resumed.stdout
    engine = RetrievalEngine.open(index_dir)
    assert len(best(engine, query, 50)) == 18


def test_ctrl_c_during_first_build_then_resume(tmp_path):
    db, index_dir = tmp_path / "db", tmp_path / "idx"
    make_collection(db)
    code = run_until(db, index_dir, 3, signal.SIGINT, tmp_path / "interrupted")
    assert code == 130
    engine = RetrievalEngine.open(index_dir)
    assert 3 <= committed_images(index_dir) < 18
    with pytest.raises(VocabularyError, match="no vocabulary yet"):
        engine.query(db / "china_0" / "view0.png")
    engine.close()
    resumed = run(tmp_path / "resumed", *index_args(db, index_dir))
    assert resumed.returncode == 0, resumed.stderr
    engine = RetrievalEngine.open(index_dir)
    assert best(engine, db / "china_0" / "view0.png", 1)[0].path == "china_0/view0.png"
    assert not [p for p in index_dir.rglob("*.tmp*")]


@pytest.mark.parametrize("point", KILL_POINTS, ids=[p for p, _ in KILL_POINTS])
def test_sigkill_at_each_step_of_an_update(point, tmp_path):
    """An update (8 new images onto an index of 8, SIFT) killed in each of its steps in turn:
    extracting, committing a batch, retraining the vocabulary the collection outgrew,
    writing the vectors' checkpoint, linking the new images. Each time the index opens and
    answers, and the next run completes it without a duplicate row."""
    from dalf_retrieval.engine import IndexConfig

    db, index_dir = tmp_path / "db", tmp_path / "idx"
    make_collection(db / "old", objects_per_photo=2, views=2)
    # 878 keypoints support 87 words; the 2,161 after the update the full 200: the update retrains
    engine = RetrievalEngine.create(index_dir, IndexConfig(method="sift", vocab_size=200, sample=2000))
    engine.index_folder(db)
    vocabulary = engine.quantiser.size
    engine.close()
    make_collection(db / "new", objects_per_photo=2, views=2, size=(320, 240))
    args = ["index", str(db), "--index-dir", str(index_dir), "--quiet"]

    killed = run(tmp_path / "killed", *args, kill=point)
    assert killed.returncode == -signal.SIGKILL, f"not killed at {point}: {killed.stderr}"
    engine = RetrievalEngine.open(index_dir)  # opens, whatever the moment
    assert best(engine, db / "old" / "flower_0" / "view0.png", 1)[0].path == "old/flower_0/view0.png"
    engine.close()

    resumed = run(tmp_path / "resumed", *args)  # the next run
    assert resumed.returncode == 0, resumed.stderr
    engine = RetrievalEngine.open(index_dir)
    keys = [path for path, in indexed(index_dir)]
    assert len(keys) == len(set(keys)) == 16, f"killed at {point}"
    assert engine.quantiser.size > vocabulary, f"killed at {point}: the vocabulary was not retrained"
    assert all(linked for linked, in indexed(index_dir, "linked")), f"killed at {point}: images left unlinked"
    assert best(engine, db / "new" / "flower_0" / "view0.png", 1)[0].path == "new/flower_0/view0.png"
    engine.close()


def test_an_8000x6000_photo_under_an_8_gb_address_space_limit(tmp_path, weights_path):
    """The big photo is indexed downscaled (max_side), and every other image with it (in
    float32: 'auto' would quantise DALF for OpenVINO first, a minute and a half, which is not
    what this test is about). A fresh interpreter, not a fork: the limit counts the whole
    address space, and a fork's would start with the test process's."""
    import resource

    import cv2

    db = tmp_path / "db"
    paths = make_collection(db, objects_per_photo=1, views=1)
    big = cv2.resize(cv2.imread(str(paths[0])), (8000, 6000), interpolation=cv2.INTER_CUBIC)
    (db / "big").mkdir()
    cv2.imwrite(str(db / "big" / "photo.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    del big

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))

    result = subprocess.run(
        [sys.executable, "-m", "dalf_retrieval", "index", str(db), "--index-dir", str(tmp_path / "idx"), "--precision", "float32",
         "--quiet"],
        capture_output=True, text=True, preexec_fn=limit, timeout=600,
    )
    assert result.returncode == 0, result.stderr
    assert f"{len(paths) + 1} indexed, 0 unchanged, 0 skipped" in result.stdout
    RetrievalEngine.open(tmp_path / "idx").close()
    row = next(r[1:] for r in indexed(tmp_path / "idx", "path, width, height, n_keypoints") if r[0] == "big/photo.jpg")
    assert row[:2] == (8000, 6000) and row[2] > 0
