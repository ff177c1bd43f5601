"""The features database: what it stores, that removal frees space, readers beside the
writer, indexes of formats 1 and 2, damage, read-only media, and SIGKILL mid-write."""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import time

import numpy as np
import pytest

from dalf_model import Features
from dalf_model.atomic import out_of_room
from dalf_retrieval.index import guarded_sqlite
from dalf_retrieval.index.directory import FEATURES_DB
from dalf_retrieval.errors import DamagedIndexError
from dalf_retrieval.index.features_store import HEADER, FeatureStore, decode_features, encode_features



def sha(i: int) -> str:
    return f"{i:064x}"


def features(seed: int, count: int = 1024, size: int = 128, binary: bool = False) -> Features:
    rng = np.random.default_rng(seed)
    if binary:
        descriptors = (rng.random((count, size)) < 0.5).astype(np.float32)
    else:
        descriptors = rng.standard_normal((count, size)).astype(np.float32)
        descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    return Features((rng.random((count, 2)) * 640).astype(np.float32), rng.standard_normal(count).astype(np.float32),
                    descriptors, (480, 640))


def as_stored(given: Features) -> Features:
    return Features(*decode_features(encode_features(given.keypoints, given.scores, given.descriptors))[:3], given.image_size)


def assert_same(a: Features, b: Features) -> None:
    for name in ("keypoints", "scores", "descriptors"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == np.float32 and np.array_equal(x, y), name


def test_what_is_stored_is_what_save_returns(tmp_path):
    store = FeatureStore(tmp_path)
    given = features(0)
    stored = store.save(sha(0), given)
    assert np.array_equal(stored.descriptors, given.descriptors.astype(np.float16).astype(np.float32))
    assert np.array_equal(stored.keypoints, given.keypoints) and stored.image_size == given.image_size
    assert_same(store.load(sha(0), (480, 640)), stored)
    assert np.array_equal(store.descriptors(sha(0)), stored.descriptors)
    binary = features(1, 300, 256, binary=True)  # ORB's bits: kept exactly, 16x smaller than float16
    assert_same(store.save(sha(1), binary), binary)
    assert_same(store.load(sha(1), (480, 640)), binary)
    empty = store.save(sha(2), Features.empty((9, 9), 61))
    assert store.load(sha(2), (9, 9)).descriptors.shape == empty.descriptors.shape == (0, 61)
    sizes = dict(store._connection().execute("select sha256, length(data) from features"))
    assert sizes == {sha(0): HEADER.size + 1024 * (12 + 256), sha(1): HEADER.size + 300 * (12 + 32), sha(2): HEADER.size}
    again = store.save(sha(0), features(3))  # a re-extraction replaces the row
    assert_same(store.load(sha(0), (480, 640)), again)
    store.close()


def test_missing_and_damaged_features_are_named(tmp_path):
    store = FeatureStore(tmp_path)
    store.save(sha(0), features(0, 10))
    with pytest.raises(FileNotFoundError, match=f"{FEATURES_DB}: no features stored for {sha(5)}"):
        store.load(sha(5), (1, 1))
    store._connection().execute("update features set data = x'00ff' where sha256 = ?", (sha(0),)).connection.commit()
    with pytest.raises(ValueError, match=f"{FEATURES_DB}: the features of {sha(0)} are damaged"):
        store.descriptors(sha(0))
    with pytest.raises(ValueError, match="disagree"):
        encode_features(np.zeros((3, 2)), np.zeros(2), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="the header promises"):
        decode_features(encode_features(np.zeros((3, 2)), np.zeros(3), np.full((3, 4), 0.5))[:-1])
    store.close()
    (tmp_path / FEATURES_DB).write_bytes(b"not a database" * 100)
    damaged = FeatureStore(tmp_path, read_only=True)
    assert "damaged or not a features database" in damaged.integrity()[0]
    with pytest.raises(DamagedIndexError, match=f"{FEATURES_DB}: damaged or not a features database"):
        damaged.load(sha(0), (1, 1))


def test_removal_gives_the_space_back(tmp_path):
    store = FeatureStore(tmp_path)
    for i in range(60):
        store.save(sha(i), features(i))
    assert store._connection().execute("pragma auto_vacuum").fetchone() == (2,)  # incremental
    store.close()
    full = (tmp_path / FEATURES_DB).stat().st_size
    store = FeatureStore(tmp_path)
    for i in range(50):
        store.remove(sha(i))
    assert store._connection().execute("pragma freelist_count").fetchone() == (0,)
    store.close()  # the last connection checkpoints the WAL: the file is cut to its pages
    assert (tmp_path / FEATURES_DB).stat().st_size < 0.2 * full
    reader = FeatureStore(tmp_path, read_only=True)
    assert reader.integrity() == ["ok"] and reader.unused(set()) == [sha(i) for i in range(50, 60)]
    assert_same(reader.load(sha(55), (480, 640)), as_stored(features(55)))


def test_a_reader_beside_the_writer(tmp_path):
    """A read-only store opened before the database exists finds what the writer stores
    later, and a removal meanwhile reads as a missing file, as callers expect."""
    reader = FeatureStore(tmp_path, read_only=True)
    with pytest.raises(FileNotFoundError):
        reader.load(sha(0), (1, 1))
    assert reader.integrity() == ["ok"] and reader.unused({sha(0)}) == []
    assert not (tmp_path / FEATURES_DB).exists()  # reading never creates it
    writer = FeatureStore(tmp_path)
    stored = writer.save(sha(0), features(0))
    assert_same(reader.load(sha(0), (480, 640)), stored)
    writer.save(sha(1), features(1))
    writer.remove(sha(0))
    with pytest.raises(FileNotFoundError):
        reader.load(sha(0), (480, 640))
    assert reader.descriptors(sha(1)).shape == (1024, 128)
    reader.close()
    writer.close()


@pytest.mark.parametrize("with_wal", [False, True])
def test_read_only_media(tmp_path, read_only_storage, with_wal):
    store = FeatureStore(tmp_path / "idx")
    expected = [store.save(sha(i), features(i, 64)) for i in range(3)]
    if with_wal:  # copied while the writer had uncheckpointed rows: -wal and -shm travel along
        store._connection().execute("pragma wal_autocheckpoint = 0")
        expected.append(store.save(sha(3), features(3, 64)))
        shutil.copytree(tmp_path / "idx", read_only_storage / "idx")
        assert (read_only_storage / "idx" / f"{FEATURES_DB}-wal").stat().st_size > 0
    store.close()
    if not with_wal:
        shutil.copytree(tmp_path / "idx", read_only_storage / "idx")
    subprocess.run(["mount", "-o", "remount,ro", str(read_only_storage)], check=True)
    reader = FeatureStore(read_only_storage / "idx", read_only=True)
    for i, stored in enumerate(expected):
        assert_same(reader.load(sha(i), (480, 640)), stored)
    assert reader.integrity() == ["ok"]
    reader.close()


def test_a_disk_that_fills_while_the_database_is_made_leaves_no_broken_database(read_only_storage):
    """With only a few KB free, creating the database and storing the first features either
    works or fails for want of room; once there is room again, the database opens whole (or is not
    there) and nothing of the failed attempt is left beside it. The table was once committed in
    WAL mode, where a full disk failed the checkpoint at close silently: the file renamed into
    place lacked the table ("malformed"), and its WAL stayed behind under the temporary name."""
    filler = read_only_storage / "filler"
    for free_kb in range(0, 160, 4):
        directory = read_only_storage / f"idx{free_kb}"
        directory.mkdir()
        filler.write_bytes(b"")
        room = shutil.disk_usage(read_only_storage).free - free_kb * 1024
        with open(filler, "wb") as handle:  # a tmpfs counts whole pages: fill to within free_kb
            handle.truncate(0)
            handle.write(b"\0" * max(room, 0))
        store = FeatureStore(directory)
        try:
            store.save(sha(1), features(1, 64))
        except (OSError, sqlite3.OperationalError) as err:  # as the command line's handler sorts them
            assert out_of_room(err) or guarded_sqlite.is_full(err), (free_kb, err)
        finally:
            store.close()
        filler.unlink()
        left = {p.name for p in directory.iterdir()}  # a WAL not checkpointed for want of room is the database's own
        assert left <= {FEATURES_DB, f"{FEATURES_DB}-wal", f"{FEATURES_DB}-shm"}, (free_kb, left)
        reopened = FeatureStore(directory)
        if (directory / FEATURES_DB).exists():
            assert reopened.integrity() == ["ok"], free_kb
            reopened.save(sha(2), features(2, 64))
        reopened.close()
        shutil.rmtree(directory)


def _write_until_killed(directory, start: int, acks: int) -> None:
    """In a forked child: save (and now and then remove) entries, reporting each once it
    has returned; never returns."""
    try:
        store = FeatureStore(directory)
        for i in range(start, start + 100_000):
            store.save(sha(i), features(i, 1024))
            os.write(acks, f"saved {i}\n".encode())
            if i % 3 == 2:
                store.remove(sha(i - 1))
                os.write(acks, f"removed {i - 1}\n".encode())
    finally:
        os._exit(1)


@pytest.mark.slow
def test_sigkill_mid_write_loses_no_committed_row(tmp_path):
    """Killed at 10 random moments of saving and removing (most of a save is writing and
    syncing its blob): every save and removal that returned holds, the one in flight either
    happened or not, and the database stays sound."""
    saved, removed, uncertain = set(), set(), set()
    for point, delay in enumerate(np.random.default_rng(0).uniform(0.02, 0.4, 10)):
        start = 1000 * point
        read, write = os.pipe()
        child = os.fork()
        if child == 0:
            os.close(read)
            _write_until_killed(tmp_path, start, write)
        os.close(write)
        time.sleep(delay)
        os.kill(child, signal.SIGKILL)
        os.waitpid(child, 0)
        with os.fdopen(read) as acks:
            lines = acks.read().split()
        done = [(what, int(i)) for what, i in zip(lines[::2], lines[1::2])]
        saved |= {i for what, i in done if what == "saved"}
        removed |= {i for what, i in done if what == "removed"}
        what, last = done[-1] if done else ("removed", start - 2)
        uncertain.add(last - 1 if what == "saved" and last % 3 == 2 else last + (1 if what == "saved" else 2))
        reader = FeatureStore(tmp_path, read_only=True)
        assert reader.integrity() == ["ok"]
        present = {int(s, 16) for s in reader.unused(set())}
        assert present - uncertain == saved - removed - uncertain, f"killed after {delay:.2f} s"
        for i in (present - uncertain) & set(range(start, start + 1000)):
            assert_same(reader.load(sha(i), (480, 640)), as_stored(features(i, 1024)))
        reader.close()
    assert len(saved) > 40 and removed
