"""Faults that must never lose an index: a damaged or foreign database, an index directory
that is a file, a creation cut short, two first builds at once, read-only storage."""

from __future__ import annotations

import errno
import os
import shutil
import sqlite3
import subprocess

import cv2
import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.index.directory import CREATING_FILE, index_state, writer_lock
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import DamagedIndexError, IndexNotFoundError, RetrievalError
from dalf_retrieval.samples import make_sample_collection

from damage import damage_a_data_page

runner = CliRunner()
CONFIG = IndexConfig(method="sift", vocab_size=10, sample=1000)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    root = tmp_path_factory.mktemp("db")
    make_sample_collection(root, objects_per_photo=2, views=2)
    return root


@pytest.fixture(scope="module")
def built_once(collection, tmp_path_factory):
    directory = tmp_path_factory.mktemp("built") / "idx"
    engine = RetrievalEngine.create(directory, CONFIG)
    engine.index_folder(collection)
    engine.close()
    return directory


@pytest.fixture
def built(built_once, tmp_path):
    """The index of ``collection``, this test's copy to damage or fill (built once: its
    files are all there is to it, and the images it names stay where they are)."""
    directory = tmp_path / "idx"
    shutil.copytree(built_once, directory)
    return directory


def snapshot(directory):
    return {p.relative_to(directory): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def cli(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


def test_a_damaged_database_is_refused_and_left_untouched(built, collection):
    with open(built / "index.sqlite", "r+b") as db:
        db.write(b"\0" * 16)  # the SQLite header
    before = snapshot(built)
    assert index_state(built).startswith("index.sqlite is damaged")
    with pytest.raises(DamagedIndexError, match="damaged or not an SQLite database.*left untouched"):
        RetrievalEngine.open(built)
    with pytest.raises(DamagedIndexError):
        RetrievalEngine.open_or_create(built, method="sift", vocab_size=10, sample=1000)
    for command in (["index", collection, "--index-dir", built, "--method", "sift", "-q"],
                    ["query", collection / "flower_0" / "view0.png", "--index-dir", built],
                    ["info", "--index-dir", built]):
        result = cli(*command)
        assert result.exit_code == 1 and result.output.count("left untouched") == 1  # said once
        assert len(result.output.strip().splitlines()) == 1
    assert snapshot(built) == before  # nothing deleted, nothing rewritten


def test_a_foreign_database_is_not_replaced(tmp_path, collection):
    directory = tmp_path / "idx"
    directory.mkdir()
    other = sqlite3.connect(directory / "index.sqlite")
    other.execute("create table notes (text)")
    other.execute("insert into notes values ('mine')")
    other.commit()
    other.close()
    result = cli("index", collection, "--index-dir", directory, "--method", "sift", "-q")
    assert result.exit_code == 1 and "not a dalf-retrieval index" in result.output
    assert sqlite3.connect(directory / "index.sqlite").execute("select text from notes").fetchall() == [("mine",)]


def test_an_index_directory_that_is_a_file(tmp_path, collection):
    path = tmp_path / "file"
    path.write_text("not a folder")
    for command in (["index", collection, "--index-dir", path, "-q"], ["query", collection / "flower_0" / "view0.png", "--index-dir", path]):
        result = cli(*command)
        assert result.exit_code == 1 and f"{path}: not a directory" in result.output
    assert path.read_text() == "not a folder"


def test_a_creation_cut_short_is_detected_and_redone(tmp_path, collection):
    directory = tmp_path / "idx"
    directory.mkdir()
    (directory / CREATING_FILE).touch()
    sqlite3.connect(directory / "index.sqlite").execute("create table images (id)").connection.close()
    with pytest.raises(IndexNotFoundError, match="creation was cut short"):
        RetrievalEngine.open(directory)
    engine = RetrievalEngine.open_or_create(directory, method="sift", vocab_size=10, sample=1000)
    assert not (directory / CREATING_FILE).exists() and index_state(directory) == "ready"
    engine.index_folder(collection)
    assert len(engine.parts().store.images()) == 8
    engine.close()


def test_an_index_being_built_says_so(tmp_path, collection):
    """While the first build runs, readers are told it is being built, not that it was cut short."""
    directory = tmp_path / "idx"
    directory.mkdir()
    held = writer_lock(directory)  # the first build, creating the index
    try:
        (directory / CREATING_FILE).touch()
        with pytest.raises(IndexNotFoundError, match="is being built by another process"):
            RetrievalEngine.open(directory)
        (directory / CREATING_FILE).unlink()
    finally:
        held.close()
    RetrievalEngine.create(directory, CONFIG).close()  # made, no images yet: no vocabulary
    held = writer_lock(directory)  # its first images being indexed
    try:
        with RetrievalEngine.open(directory) as reader:
            with pytest.raises(RetrievalError, match="the index is being built"):
                reader.query(collection / "flower_0" / "view0.png")
    finally:
        held.close()
    with RetrievalEngine.open(directory) as reader, pytest.raises(RetrievalError, match="no vocabulary yet"):
        reader.query(collection / "flower_0" / "view0.png")


def test_the_writer_lock_comes_before_any_file(tmp_path):
    directory = tmp_path / "idx"
    directory.mkdir()
    held = writer_lock(directory)  # another first build holds the index
    try:
        with pytest.raises(RetrievalError, match="another process is writing"):
            RetrievalEngine.create(directory, CONFIG)
        assert not (directory / "index.sqlite").exists() and not (directory / CREATING_FILE).exists()
    finally:
        held.close()
    RetrievalEngine.create(directory, CONFIG).close()
    assert index_state(directory) == "ready"


@pytest.mark.parametrize("with_wal", [False, True])
def test_a_read_only_index_answers_queries_and_refuses_writes(built, collection, read_only_storage, with_wal):
    media = read_only_storage / "idx"
    if with_wal:  # copied while a writer had uncheckpointed changes: -wal and -shm travel along
        writer = sqlite3.connect(built / "index.sqlite")
        writer.execute("pragma wal_autocheckpoint = 0")
        writer.execute("insert or replace into index_info (key, value) values ('note', 'copied live')")
        writer.commit()
        shutil.copytree(built, media)
        writer.close()
        assert (media / "index.sqlite-wal").exists()
    else:
        shutil.copytree(built, media)
    subprocess.run(["mount", "-o", "remount,ro", str(read_only_storage)], check=True)
    engine = RetrievalEngine.open(media)
    assert engine.query(collection / "flower_0" / "view0.png", k=1)[0].path == "flower_0/view0.png"
    assert engine.summary()["images"] == 8
    engine.close()
    with pytest.raises(RetrievalError, match="cannot write to this index: it is read-only"):
        RetrievalEngine.open(media, read_only=False)
    assert cli("info", "--index-dir", media).exit_code == 0
    result = cli("index", collection, "--index-dir", media, "-q")
    assert result.exit_code == 1 and "read-only" in result.output


def test_an_unexpected_error_is_one_line_with_its_traceback_logged(monkeypatch, tmp_path, built):
    from dalf_model.weights import ENV_CACHE_DIR

    monkeypatch.setenv(ENV_CACHE_DIR, str(tmp_path / "cache"))

    def broken(*args, **kwargs):
        raise ValueError("boom\nsecond line")

    monkeypatch.setattr(RetrievalEngine, "summary", broken)
    result = cli("info", "--index-dir", built)
    assert result.exit_code == 1 and "unexpected ValueError: boom (traceback in" in result.output
    assert len(result.output.strip().splitlines()) == 1
    logs = list((tmp_path / "cache" / "logs").glob("error-*.log"))
    assert len(logs) == 1 and "Traceback" in logs[0].read_text() and "boom" in logs[0].read_text()
    verbose = runner.invoke(app, ["--verbose", "info", "--index-dir", str(built)])
    assert verbose.exit_code == 1 and "Traceback" in verbose.output and "second line" in verbose.output
    usage = runner.invoke(app, ["query"])  # a missing argument is a usage error
    assert usage.exit_code == 2


def test_a_full_disk_mid_update_keeps_what_was_committed(built, collection, tmp_path, monkeypatch):
    from dalf_retrieval import ingest
    from dalf_retrieval.index.features_store import FeatureStore

    more = tmp_path / "more"
    make_sample_collection(more, objects_per_photo=3, views=2, size=(320, 240))  # other pixels: no duplicates
    save_many, calls = FeatureStore.save_many, {"n": 0}

    def fills_up(self, items):
        calls["n"] += 1
        if calls["n"] >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return save_many(self, items)

    engine = RetrievalEngine.open(built, read_only=False)
    before = len(engine.parts().store.images())
    monkeypatch.setattr(ingest, "COMMIT_IMAGES", 1)  # one commit an image: the count below is exact
    monkeypatch.setattr(FeatureStore, "save_many", fills_up)
    with pytest.raises(RetrievalError, match="the disk is full; the 2 images indexed before are kept"):
        engine.index_folder(more, prune=False)
    engine.close()
    monkeypatch.setattr(FeatureStore, "save_many", save_many)
    reader = RetrievalEngine.open(built)
    assert len(reader.parts().store.images()) == before + 2
    assert reader.query(collection / "flower_0" / "view0.png", k=1)[0].path == "flower_0/view0.png"
    reader.close()
    assert not list(built.rglob(".*.tmp*"))  # no half-written file left behind
    writer = RetrievalEngine.open(built, read_only=False)
    writer.index_folder(more, prune=False)  # room again: it goes on
    rows = [(r["root"], r["path"]) for r in writer.parts().store.images()]
    assert len(rows) == len(set(rows)) == before + 12  # every new image once
    writer.close()


@pytest.mark.slow  # six runs of index on a tmpfs remounted each time
def test_a_disk_filled_during_index_gives_one_line_and_a_sound_index(collection, read_only_storage):
    """A disk too small at whatever point the sizes reach (creating the database, committing
    the features, ...): one line says so (no "unexpected", never "damaged"), and once there
    is room the index opens, and passes check after the next run of index finished it. Where
    each size falls depends on SQLite's and the libraries' versions; the stages after the
    commit are failed on purpose below."""
    command = ["--method", "sift", "--vocab-size", "10", "--sample", "1000", "-q"]
    outcomes = set()
    for level, size in enumerate(["8k", "64k", "200k", "400k", "600k", "2m"]):
        directory = read_only_storage / f"idx{level}"  # mounted, not yet read-only: small and writable
        subprocess.run(["mount", "-o", f"remount,size={size}", str(read_only_storage)], check=True)
        result = cli("index", collection, "--index-dir", directory, *command)
        outcomes.add(result.exit_code)
        if result.exit_code:
            assert "disk is full" in result.output and len(result.output.strip().splitlines()) == 1, (size, result.output)
            for reading in (["info"], ["check"]):  # still full: refusals maybe, never a verdict of damage
                told = cli(*reading, "--index-dir", directory)
                assert "damaged" not in told.output and "unexpected" not in told.output, (size, told.output)
        subprocess.run(["mount", "-o", "remount,size=32m", str(read_only_storage)], check=True)
        if (directory / "index.sqlite").exists():
            finished = cli("index", collection, "--index-dir", directory, *command)
            assert finished.exit_code == 0, (size, finished.output)
            checked = cli("check", "--index-dir", directory)
            assert checked.exit_code == 0, (size, result.output, checked.output)
        shutil.rmtree(directory)
    assert outcomes == {0, 1}  # the sizes reach from too small to enough


@pytest.mark.parametrize("stage", ["vocabulary", "vectors"])
def test_a_disk_full_after_the_features_were_committed_is_one_line(collection, tmp_path, stage):
    """numpy reports a short write without an error number ("109056 requested and 47072
    written") and FAISS quotes the OS's words in a RuntimeError: both are a full disk."""
    import faiss

    from dalf_retrieval import atomic

    def short_write(*args, **kwargs):
        raise OSError("109056 requested and 47072 written")

    def no_space(*args, **kwargs):
        raise RuntimeError("Error in faiss::FileIOWriter::operator(): write error ... No space left on device")

    directory = tmp_path / "idx"
    command = ["index", collection, "--index-dir", directory, "--method", "sift", "--vocab-size", "10", "--sample", "1000", "-q"]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(*((atomic.np, "save", short_write) if stage == "vocabulary" else (faiss, "write_index", no_space)))
        result = cli(*command)
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
    assert "disk is full" in result.output and "the 8 images indexed before are kept" in result.output
    assert cli(*command).exit_code == 0 and cli("check", "--index-dir", directory).exit_code == 0


def test_a_damaged_data_page_is_a_clear_refusal_and_a_check_problem(built, collection):
    damage_a_data_page(built)
    before = (built / "index.sqlite").read_bytes()
    for command in (["info", "--index-dir", built], ["query", collection / "flower_0" / "view0.png", "--index-dir", built]):
        result = cli(*command)
        assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1, result.output
        assert f"{built / 'index.sqlite'} is damaged (database disk image is malformed)" in result.output
        assert "unexpected" not in result.output
    checked = cli("check", "--index-dir", built)
    assert checked.exit_code == 1
    assert checked.output.splitlines() == ["database    PROBLEM   index.sqlite: database disk image is malformed"]
    assert (built / "index.sqlite").read_bytes() == before  # readers never rewrite it


def test_small_command_line_defects(built, collection, tmp_path):
    """-k 0 is a usage error; a FIFO is not a regular file (not "no such file"); list keeps
    a name with a newline on its one line."""
    query = collection / "flower_0" / "view0.png"
    assert cli("query", query, "-k", "0", "--index-dir", built).exit_code == 2
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    result = cli("query", fifo, "--index-dir", built)
    assert result.exit_code == 1 and f"{fifo}: not a regular file" in result.output
    odd = collection / "odd\nname"
    odd.mkdir()
    cv2.imwrite(str(odd / "x.png"), cv2.imread(str(collection / "flower_1" / "view1.png"))[::-1])
    try:
        engine = RetrievalEngine.open(built, read_only=False)
        engine.add([odd / "x.png"], root=collection)
        engine.close()
        listed = cli("list", "--index-dir", built).output.splitlines()
        assert any(line.endswith("odd\\nname/x.png  [odd\\nname]") for line in listed) and len(listed) == 9
    finally:
        shutil.rmtree(odd)
