"""Indexing with extraction on Ray (``distributed``): the index equals the plain path's, a
worker killed mid-run loses nothing and duplicates nothing, a worker dead for good stops the
run and the next resumes, images that fail are skipped with the plain path's reasons, the
command line's --ray works, and without Ray installed one line says how to get it.

Features equal the plain path's bit for bit where Ray's workers and the plain path run the
same number of torch threads (and the same CPU tuning, kept in a shared cache here). With
other thread counts the network's float32 sums are split differently, which moves keypoints
and descriptors by float rounding (see the README's Correctness): the test of the default
settings (one thread per worker, the plain path on every core) allows that, as stated there.

DALF runs where the features are the point: the Ray index equals the plain index (bit for
bit at one thread, up to rounding on every core), and its failures are skipped for the plain
path's reasons. Ray's own mechanics (a worker killed, a worker dead for good, exclusions, the
command line) run on SIFT, whose features are as deterministic and far cheaper, on images
large enough that the workers, not the writer, are the bottleneck: a killed worker then has
a batch in hand. Ray: the session's instance (``local_ray`` in tests/conftest.py). A worker
for SIFT, like a shard's actor, imports no PyTorch, so that it starts in a second, not four.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.distributed import BATCH_SIZE, INSTALL_HINT, index_folder_on_ray
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import RetrievalError
from dalf_retrieval.index.vocabulary import Quantiser
from dalf_retrieval.results import Stage

pytestmark = pytest.mark.slow  # Ray: a local instance, worker processes killed

# float32 everywhere ("auto" may pick another precision at another thread count); a
# vocabulary of few words, each trained on many samples (some 70: 1,410 keypoints), which rounding does not move
CONFIG = IndexConfig(vocab_size=20, sample=4000, precision="float32")
SIFT = IndexConfig(method="sift", vocab_size=100, sample=4000)
WORKERS = 2  # the session's Ray instance has 2 CPUs
IMAGES = 20  # in the DALF collection, in batches of DALF_BATCH: 10 batches, more than the writer keeps queued (8)
DALF_BATCH = 2
SIFT_IMAGES = 40  # in the SIFT collection, in batches of BATCH_SIZE: a killed worker's batches are redone while others run


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """20 generated images of 160 x 120 with masks: 4 objects x 4 views, 4 distractors."""
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset

    root = tmp_path_factory.mktemp("collection")
    counts = make_dataset(root, DatasetSpec(objects=4, views=4, distractors=4, size=(160, 120), seed=3))
    assert counts["images"] == IMAGES
    return root


@pytest.fixture(scope="module")
def sift_collection(collection, tmp_path_factory) -> Path:
    """40 images of 320 x 240 with masks, for SIFT: the collection's and their mirror images
    (in ``mirrored/``), at twice the size (generating them at that size takes seconds): a
    batch takes a worker longer than the writer takes to commit one."""
    root = tmp_path_factory.mktemp("sift_collection")
    for path in collection.rglob("*.png"):
        mask = path.name.endswith(".mask.png")
        pixels = cv2.resize(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), None, fx=2, fy=2,
                            interpolation=cv2.INTER_NEAREST if mask else cv2.INTER_LINEAR)
        for folder, image in ((root, pixels), (root / "mirrored", cv2.flip(pixels, 1))):
            (folder / path.parent.name).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / path.relative_to(collection)), image)
    return root


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory, tuning_file, weights_path) -> Path:
    """A cache holding the CPU tuning at the default and at one thread, which Ray's workers
    read too: every process then runs the HardNet the same way."""
    from dalf_model import tuning

    cache = tmp_path_factory.mktemp("shared_cache")
    shutil.copy(tuning_file, cache / tuning_file.name)
    measured = tuning._load(tuning_file, tuning.cpu_info().fingerprint())
    with pytest.MonkeyPatch.context() as patch, torch_threads(1):
        patch.setenv("DALF_CACHE_DIR", str(cache))
        one_thread = tuning.cpu_info().fingerprint()  # the same plans (measuring again takes half a minute)
        tuning._save(tuning._cache_path(one_thread), dataclasses.replace(measured, fingerprint=one_thread))
    return cache


@contextlib.contextmanager
def torch_threads(n: int):
    """Run a block with ``n`` torch threads."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def plain_index(directory: Path, collection: Path, cache: Path, threads: int, config: IndexConfig = CONFIG, images: int = IMAGES) -> Path:
    with pytest.MonkeyPatch.context() as patch, torch_threads(threads):
        patch.setenv("DALF_CACHE_DIR", str(cache))
        engine = RetrievalEngine.create(directory, config)
        report = engine.index_folder(collection)
        engine.close()
    assert len(report.added) == images and not report.skipped
    return directory


@pytest.fixture(scope="module")
def plain_one_thread(collection, shared_cache, tmp_path_factory) -> Path:
    """The plain path's index at one torch thread, as each Ray worker runs by default."""
    return plain_index(tmp_path_factory.mktemp("plain1") / "idx", collection, shared_cache, 1)


@pytest.fixture(scope="module")
def plain_sift(sift_collection, tmp_path_factory) -> Path:
    """The plain path's SIFT index of the SIFT collection."""
    return plain_index(tmp_path_factory.mktemp("plain_sift") / "idx", sift_collection, tmp_path_factory.mktemp("sift_cache"), 1, SIFT, SIFT_IMAGES)


@pytest.fixture
def in_shared_cache(shared_cache, monkeypatch) -> Path:
    """This test's processes, Ray's workers included, use the shared cache."""
    monkeypatch.setenv("DALF_CACHE_DIR", str(shared_cache))
    return shared_cache


def contents(directory: Path) -> dict:
    """What an index holds: rows (in id order), histograms, vocabulary, stored features."""
    engine = RetrievalEngine.open(directory)
    try:
        rows = engine.parts().store.images()
        return {
            "rows": [(r["id"], r["path"], r["label"], r["sha256"], r["width"], r["height"], r["mask_path"]) for r in rows],
            "n_keypoints": np.array([r["n_keypoints"] for r in rows]),
            "words": engine.parts().store.histograms_of([r["id"] for r in rows], engine.quantiser.size),  # (ids, counts)
            "vocabulary": engine.quantiser.centroids,
            "features": [engine.stored(r["id"])[1] for r in rows],
            "skipped": engine.parts().store.skipped(),
        }
    finally:
        engine.close()


def assert_same_index(a: Path, b: Path) -> None:
    """Bit for bit the same rows, features, vocabulary and histograms."""
    x, y = contents(a), contents(b)
    assert x["rows"] == y["rows"] and not x["skipped"] and not y["skipped"]
    assert np.array_equal(x["n_keypoints"], y["n_keypoints"])
    assert np.array_equal(x["vocabulary"], y["vocabulary"])
    assert all(np.array_equal(u, v) for u, v in zip(x["words"], y["words"]))
    for f, g in zip(x["features"], y["features"]):
        assert np.array_equal(f.keypoints, g.keypoints) and np.array_equal(f.descriptors, g.descriptors)


def assert_same_index_up_to_rounding(a: Path, b: Path) -> None:
    """The same rows; features and histograms within what float rounding moves.

    The tolerance: every row the same (id, path, label, sha256, size, mask); keypoint counts
    equal for at least 95% of the images and within 2 elsewhere (a keypoint whose logit ties
    the detection threshold within rounding may go either way); where the counts are equal,
    the same keypoints within 0.01 px (compared in (x, y) order, as near-equal scores may swap
    places) and descriptors within 2e-3 per component (stored in float16, whose step near 1 is
    5e-4; rounding moves them by about 1e-6, enough to flip one step); under one vocabulary, at
    most 1% of all descriptors in another visual word. The vocabularies themselves are compared
    (centroids within 1e-3, the stored histograms as above) only where every count agrees: the
    training samples are drawn image by image from one random stream whose draws depend on each
    image's keypoint count, so one keypoint more draws other samples for every later image and
    K-Means gives another vocabulary, as good but with other words. Measured between one and two
    threads on the 2-core Xeon: keypoints and counts identical, descriptors within 1.9e-4,
    centroids within 6.4e-6, histograms identical.
    """
    x, y = contents(a), contents(b)
    assert x["rows"] == y["rows"] and not x["skipped"] and not y["skipped"]
    differ = x["n_keypoints"] != y["n_keypoints"]
    assert differ.mean() <= 0.05 and np.abs(x["n_keypoints"] - y["n_keypoints"]).max() <= 2
    quantiser = Quantiser(x["vocabulary"])
    moved = 0.0
    for f, g in zip(x["features"], y["features"]):
        if len(f) == len(g):
            fo, go = np.lexsort(f.keypoints.T), np.lexsort(g.keypoints.T)
            assert np.abs(f.keypoints[fo] - g.keypoints[go]).max(initial=0) <= 0.01
            assert np.abs(f.descriptors[fo] - g.descriptors[go]).max(initial=0) <= 2e-3
        counts = quantiser.counts(f.descriptors).astype(np.int64), quantiser.counts(g.descriptors).astype(np.int64)
        moved += np.abs(counts[0] - counts[1]).sum() / 2  # a descriptor in another word counts twice
    assert moved <= 0.01 * x["n_keypoints"].sum()
    if not differ.any():
        assert x["vocabulary"].shape == y["vocabulary"].shape
        assert np.abs(x["vocabulary"] - y["vocabulary"]).max() < 1e-3
        (ids_x, counts_x), (ids_y, counts_y) = x["words"], y["words"]
        assert np.array_equal(ids_x, ids_y)
        assert np.abs(counts_x.astype(np.int64) - counts_y.astype(np.int64)).sum() / 2 <= 0.01 * x["n_keypoints"].sum()


def extractor_pids() -> list[int]:
    """Ray's extraction workers under this process (Ray titles them ray::Extractor)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit():
                stat = (entry / "stat").read_text()
                parents[int(entry.name)] = (int(stat.rsplit(")", 1)[1].split()[1]), (entry / "cmdline").read_bytes())
        except (OSError, ValueError, IndexError):
            continue

    def ours(pid: int) -> bool:
        while pid in parents and pid != os.getpid():
            pid = parents[pid][0]
        return pid == os.getpid()

    return sorted(pid for pid, (_, cmdline) in parents.items() if cmdline.startswith(b"ray::Extractor") and ours(pid))


def no_extractors_left() -> None:
    """Wait for the workers of earlier runs on the session's instance to be gone (they are
    stopped as a run ends), so that the workers a test finds are its run's."""
    for _ in range(300):
        if not extractor_pids():
            return
        time.sleep(0.1)
    raise AssertionError(f"Ray's extraction workers of an earlier run are still there: {extractor_pids()}")


@pytest.fixture(scope="module")
def ray_index(local_ray, collection, shared_cache, tmp_path_factory) -> tuple[Path, object, list]:
    """The collection indexed on a local Ray instance: 2 workers of one thread (the default),
    in small batches, so that there are more than the writer keeps queued."""
    directory, seen = tmp_path_factory.mktemp("ray") / "idx", []
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("DALF_CACHE_DIR", str(shared_cache))
        engine = RetrievalEngine.create(directory, CONFIG)
        report = index_folder_on_ray(engine, collection, workers=WORKERS, batch_size=DALF_BATCH,
                                     progress=lambda done, total, key: isinstance(key, Stage) or seen.append((done, total)))
        engine.close()
    return directory, report, seen


def test_ray_index_equals_the_plain_index_at_the_same_thread_count(ray_index, plain_one_thread):
    directory, report, seen = ray_index
    assert len(report.added) == IMAGES and not report.skipped and not report.unchanged
    assert seen[-1] == (IMAGES, IMAGES) and len(seen) == IMAGES // DALF_BATCH  # progress after every batch
    assert_same_index(plain_one_thread, directory)


def test_ray_index_equals_the_plain_index_on_every_core_up_to_rounding(ray_index, collection, shared_cache, tmp_path):
    plain = plain_index(tmp_path / "idx", collection, shared_cache, torch.get_num_threads())
    assert_same_index_up_to_rounding(plain, ray_index[0])


@pytest.mark.skipif(sys.platform != "linux", reason="finds Ray's worker processes in /proc")
def test_a_killed_worker_loses_and_duplicates_nothing(local_ray, sift_collection, plain_sift, tmp_path):
    killed, survivors = [], []
    no_extractors_left()

    def kill_one_worker(done: int, total: int, key: str) -> None:
        if isinstance(key, Stage):  # the work after the images
            return
        if not killed and done >= 2 * BATCH_SIZE:  # the first batches are committed
            pid = extractor_pids()[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
        if done == total:
            survivors.extend(extractor_pids())

    engine = RetrievalEngine.create(tmp_path / "idx", SIFT)
    report = index_folder_on_ray(engine, sift_collection, workers=WORKERS, progress=kill_one_worker)
    keys = [r["path"] for r in engine.parts().store.images()]
    engine.close()
    assert killed and killed[0] not in survivors and len(survivors) == WORKERS  # Ray restarted it
    assert len(keys) == len(set(keys)) == SIFT_IMAGES and sorted(report.added) == sorted(keys)
    assert_same_index(plain_sift, tmp_path / "idx")


@pytest.mark.skipif(sys.platform != "linux", reason="finds Ray's worker processes in /proc")
def test_a_worker_dead_for_good_stops_the_run_and_the_next_run_resumes(local_ray, sift_collection, tmp_path):
    """One worker each run: the pool's size is not what is tested (the test above kills one of two)."""
    from dalf_retrieval.distributed import extraction

    no_extractors_left()

    def kill_every_worker(done: int, total: int, key: str) -> None:
        for pid in extractor_pids():
            os.kill(pid, signal.SIGKILL)

    engine = RetrievalEngine.create(tmp_path / "idx", SIFT)
    with pytest.MonkeyPatch.context() as patch, pytest.raises(RetrievalError, match="died once more after 0 restarts"):
        patch.setattr(extraction, "MAX_RESTARTS", 0)
        index_folder_on_ray(engine, sift_collection, workers=1, progress=kill_every_worker)
    committed = len(engine.parts().store.images())
    assert 0 < committed < SIFT_IMAGES
    report = index_folder_on_ray(engine, sift_collection, workers=1)
    keys = [r["path"] for r in engine.parts().store.images()]
    engine.close()
    assert len(report.unchanged) == committed and len(report.added) == SIFT_IMAGES - committed
    assert len(keys) == len(set(keys)) == SIFT_IMAGES


@pytest.fixture(scope="module")
def corpus(collection, tmp_path_factory) -> Path:
    """Three good images, a copy of one, and files the plain path skips for their reasons."""
    root = tmp_path_factory.mktemp("corpus")
    good = sorted(min(collection.iterdir()).glob("view0[0-2].png"))
    for path in good:
        shutil.copy(path, root / path.name)
        shutil.copy(path.with_name(path.stem + ".mask.png"), root / (path.stem + ".mask.png"))
    shutil.copy(good[0], root / "z_copy.png")
    (root / "zero.png").write_bytes(b"")
    (root / "text.jpg").write_text("this is not a JPEG")
    photo = cv2.imread(str(good[0]))
    cv2.imwrite(str(root / "one_pixel.png"), photo[:1, :1])
    cv2.imwrite(str(root / "wrong_mask.png"), cv2.flip(photo, 0))
    cv2.imwrite(str(root / "wrong_mask.mask.png"), np.full((10, 10), 255, np.uint8))
    return root


def test_failed_images_are_skipped_as_without_ray_and_a_rerun_resumes_and_prunes(local_ray, corpus, in_shared_cache, tmp_path):
    corpus = shutil.copytree(corpus, tmp_path / "db")  # a file is removed below
    plain = RetrievalEngine.create(tmp_path / "plain", CONFIG)
    expected = plain.index_folder(corpus)
    plain.close()
    engine = RetrievalEngine.create(tmp_path / "ray", CONFIG)
    report = index_folder_on_ray(engine, corpus, workers=1)
    assert sorted(report.added) == sorted(expected.added) == ["view00.png", "view01.png", "view02.png"]
    assert report.skipped == expected.skipped and set(report.skipped) == {"z_copy.png", "zero.png", "text.jpg", "one_pixel.png", "wrong_mask.png"}
    assert report.skipped["z_copy.png"] == "duplicate of view00.png"
    assert {r["path"]: r["reason"] for r in engine.parts().store.skipped()} == report.skipped
    (corpus / "view02.png").unlink()
    again = index_folder_on_ray(engine, corpus, workers=1)  # the failed files are tried again (on Ray), the gone one pruned
    assert again.added == [] and sorted(again.unchanged) == ["view00.png", "view01.png"] and again.skipped == expected.skipped
    assert again.removed == ["view02.png"] and [r["path"] for r in engine.parts().store.images()] == ["view00.png", "view01.png"]
    engine.close()


def test_a_worker_for_opencv_features_and_a_shards_actor_import_no_pytorch(corpus, tmp_path):
    """Ray starts them in a second, not in the four PyTorch's import takes, and each holds
    some 180 MB less, on every node."""
    script = ("import sys; from dalf_retrieval.distributed.extraction import Extractor; from dalf_retrieval.distributed.shard import ShardActor; "
              f"features = Extractor('sift', 1024, 'float32', 0, 1600, 16, 1).extract([({str(corpus / 'view00.png')!r}, None)]); "
              f"ShardActor({str(tmp_path)!r}); print(len(features[0]), 'torch' in sys.modules)")
    found, torch_loaded = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.split()
    assert int(found) > 0 and torch_loaded == "False"


def test_removed_files_and_patterns_stay_out_as_without_ray(local_ray, corpus, tmp_path):
    engine = RetrievalEngine.create(tmp_path / "ray", IndexConfig(method="sift", vocab_size=20, sample=200))
    first = index_folder_on_ray(engine, corpus, workers=1, exclude=["view01.png", "z_*", "*.jpg", "wrong_*", "zero.png"])
    assert sorted(first.added) == ["one_pixel.png", "view00.png", "view02.png"]  # SIFT finds keypoints in one pixel
    assert first.excluded == ["text.jpg", "view01.png", "wrong_mask.png", "z_copy.png", "zero.png"] and first.skipped == {}
    engine.remove([corpus / "view00.png"])
    again = index_folder_on_ray(engine, corpus, workers=1, exclude=["z_*"])  # the copy of view00 is no duplicate now
    assert again.added == ["view01.png"] and again.excluded == ["view00.png", "z_copy.png"] and again.removed == []
    back = index_folder_on_ray(engine, corpus, workers=1, exclude=["z_*"], include_removed=True)
    assert back.added == ["view00.png"] and back.excluded == ["z_copy.png"] and engine.removed() == []
    engine.close()


def test_cli_index_on_a_local_ray_instance(corpus, tmp_path, local_ray):
    arguments = ["index", str(corpus), "--index-dir", str(tmp_path / "idx"), "--ray",
                 "--method", "sift", "--vocab-size", "20", "--sample", "200", "--quiet"]  # SIFT: the command's Ray, not DALF, is tested
    # in a process of its own, the command starts its own local instance
    first = subprocess.run([sys.executable, "-m", "dalf_retrieval", *arguments], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    # SIFT finds keypoints in one pixel: 4 indexed; the copy, the empty, the non-JPEG and the wrong mask skipped
    assert first.stdout.splitlines()[-1].startswith("4 indexed, 0 unchanged, 4 skipped, 0 gone from disk in ")
    again = CliRunner().invoke(app, arguments)  # in this process, on the session's instance (starting one takes seconds)
    assert again.exit_code == 0 and again.stdout.splitlines()[-1].startswith("0 indexed, 4 unchanged, 4 skipped, 0 gone from disk in ")


def test_without_ray_one_line_says_how_to_install_it(corpus, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails as when it is not installed
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift", vocab_size=20, sample=200))
    with pytest.raises(RetrievalError, match="needs Ray, which is not installed") as raised:
        index_folder_on_ray(engine, corpus)
    assert INSTALL_HINT in str(raised.value) and "--" not in str(raised.value)
    engine.close()
    result = CliRunner().invoke(app, ["index", str(corpus), "--index-dir", str(tmp_path / "cli"), "--ray"])
    assert result.exit_code == 1 and INSTALL_HINT in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "cli").exists()
