"""``dalf-retrieve snapshot``: a copy of a live index that opens, passes ``check`` and answers as
the source did at the change it shows, taken while a writer adds and removes images and a
reader queries; a snapshot killed midway leaves no destination."""

from __future__ import annotations

import multiprocessing
import os
import shutil
import signal
import sqlite3
import threading
import time

import pytest
from typer.testing import CliRunner

from dalf_model.image_io import load_image
from dalf_retrieval.cli import app
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import RetrievalError
from dalf_retrieval.index import snapshot
from dalf_retrieval.samples import make_sample_collection

runner = CliRunner()
CONFIG = IndexConfig(method="sift", vocab_size=10, sample=1000)


@pytest.fixture
def collection(tmp_path):
    root = tmp_path / "photos"
    return root, make_sample_collection(root, objects_per_photo=3, views=3)


def top(engine: RetrievalEngine, query) -> list[tuple[str, float, int | None]]:
    return [(h.path, round(h.score, 5), h.verified) for h in engine.query(query, k=20, exclude_self=False)]


def moment(directory) -> tuple[int, int]:
    """The change an index shows and its vector checkpoint's: a rebuild of the vectors writes a
    checkpoint with a new idf at the same change, and readers opening the index after it rank
    with that idf (slightly other scores), those before it with the previous one."""
    db = sqlite3.connect(directory / "index.sqlite")
    info = dict(db.execute("select key, value from index_info where key in ('generation', 'vectors_checkpoint')"))
    db.close()
    return int(info["generation"]), int(info.get("vectors_checkpoint", -1))


def passes_check(directory) -> bool:
    result = runner.invoke(app, ["check", "--index-dir", str(directory)])
    return result.exit_code == 0


def test_a_snapshot_answers_as_the_source_and_passes_check(collection, tmp_path):
    root, paths = collection
    with RetrievalEngine.create(tmp_path / "idx", CONFIG) as writer:
        writer.index_folder(root)
        generation = writer.generation()
    with RetrievalEngine.open(tmp_path / "idx") as source:  # a reader stays open, as a server's would
        result = runner.invoke(app, ["snapshot", str(tmp_path / "copy"), "--index-dir", str(tmp_path / "idx")])
        assert result.exit_code == 0, result.output
        assert f"{len(paths)} images, change {generation}" in result.output
        assert sorted(p.name for p in (tmp_path / "copy").iterdir()) == sorted(  # complete databases, no WAL
            p.name for p in (tmp_path / "idx").iterdir() if p.name != "index.lock" and not p.name.endswith(("-wal", "-shm")))
        with RetrievalEngine.open(tmp_path / "copy") as copy:
            assert copy.generation() == generation
            for query in paths[::4]:
                assert top(copy, query) == top(source, query)
    assert passes_check(tmp_path / "copy")


def test_refusals_are_one_line_and_change_nothing(collection, tmp_path):
    root, _ = collection
    with RetrievalEngine.create(tmp_path / "idx", CONFIG) as writer:
        writer.index_folder(root)
    (tmp_path / "taken").mkdir()
    for destination, message in [(tmp_path / "taken", "already exists"), (tmp_path / "idx" / "inner", "inside the index"),
                                 (tmp_path / "copy", "no index to snapshot")]:
        index_dir = tmp_path / ("nothing" if message == "no index to snapshot" else "idx")
        result = runner.invoke(app, ["snapshot", str(destination), "--index-dir", str(index_dir)])
        assert result.exit_code == 1 and message in result.output and len(result.output.strip().splitlines()) == 1, result.output
    assert not (tmp_path / "copy").exists() and not (tmp_path / "idx" / "inner").exists()
    assert list((tmp_path / "taken").iterdir()) == []


def test_snapshots_during_updates_and_queries_are_each_one_change_of_the_source(collection, tmp_path):
    """A writer adds the collection an image at a time and removes every third image it added,
    recording after each change the answers a reader opening the index then gets; snapshots are taken meanwhile, beside a
    reader's queries. Each passes check, and each taken between two changes (the writer
    pauses there) answers exactly as a reader opening the source at that moment did."""
    root, paths = collection
    with RetrievalEngine.create(tmp_path / "idx", CONFIG) as writer:
        writer.add(paths[:4], root=root)  # a vocabulary exists from here on
    queries, answers, done, failures = paths[:2], {}, threading.Event(), []

    def write() -> None:
        try:
            with RetrievalEngine.open(tmp_path / "idx", read_only=False) as engine:
                for n, path in enumerate(paths[4:], 1):
                    engine.add([path], root=root)
                    if n % 3 == 0:
                        engine.remove([path])
                    with RetrievalEngine.open(tmp_path / "idx") as reader:  # the source as a reader opening it now sees it
                        answers[moment(tmp_path / "idx")] = [top(reader, q) for q in queries]
                    time.sleep(0.15)
        except Exception as err:  # noqa: BLE001 (reported by the test below)
            failures.append(err)
        finally:
            done.set()

    thread = threading.Thread(target=write)
    thread.start()
    taken = []
    with RetrievalEngine.open(tmp_path / "idx") as reader:
        while not done.is_set():
            top(reader, queries[0])
            taken.append(snapshot.take_snapshot(tmp_path / "idx", tmp_path / f"copy{len(taken)}"))
    thread.join()
    assert not failures, failures
    compared = 0
    for shot in taken:
        assert passes_check(shot.destination), shot
        with RetrievalEngine.open(shot.destination) as copy:
            assert copy.generation() == shot.generation == moment(shot.destination)[0]
            if moment(shot.destination) in answers:
                assert [top(copy, q) for q in queries] == answers[moment(shot.destination)], shot
                compared += 1
    assert len(taken) >= 5 and compared >= 3, (len(taken), compared, sorted(answers))


def _snapshot_killed_at(source, destination, name: str) -> None:
    """In a forked child: SIGKILL at the first call of ``snapshot.<name>``."""
    setattr(snapshot, name, lambda *args: os.kill(os.getpid(), signal.SIGKILL))
    snapshot.take_snapshot(source, destination)
    os._exit(0)


@pytest.mark.parametrize("point", ["_copy_file", "_keep_only", "_sync_folder"])
def test_a_snapshot_killed_midway_leaves_no_destination_and_the_next_one_cleans_up(collection, tmp_path, point):
    root, paths = collection
    with RetrievalEngine.create(tmp_path / "idx", CONFIG) as writer:
        writer.index_folder(root)
    child = multiprocessing.get_context("fork").Process(target=_snapshot_killed_at, args=(tmp_path / "idx", tmp_path / "copy", point))
    child.start()
    child.join(60)
    assert child.exitcode == -signal.SIGKILL
    assert not (tmp_path / "copy").exists()
    left = list(tmp_path.glob(".copy.snapshot-*"))
    assert len(left) == 1  # the child's unfinished folder, hidden
    taken = snapshot.take_snapshot(tmp_path / "idx", tmp_path / "copy")
    assert taken.images == len(paths) and not list(tmp_path.glob(".copy.snapshot-*")) and passes_check(tmp_path / "copy")
    shutil.rmtree(tmp_path / "copy")


def test_an_index_whose_first_update_has_not_finished_is_refused(collection, tmp_path):
    root, _ = collection
    with RetrievalEngine.create(tmp_path / "idx", CONFIG) as engine:
        entries = engine.scan_folder(root).entries[:3]
        features = {e.key: engine.extract(load_image(e.path), None) for e in entries}
        engine.add_features(entries, features, root, finish=False)  # rows, no vocabulary yet
        with pytest.raises(RetrievalError, match="is being built"):
            engine.snapshot(tmp_path / "copy")
    assert not (tmp_path / "copy").exists() and not list(tmp_path.glob(".copy.snapshot-*"))
