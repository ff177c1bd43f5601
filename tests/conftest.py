"""Shared fixtures: where ../shared lives, the released weights, and a private cache dir.

The tests mirror the packages (``tests/model`` for ``dalf_model``, ``tests/index`` for
``dalf_retrieval.index``, ...); helpers they share are in ``tests/helpers``."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
WEIGHTS = SHARED / "weights" / "dalf_ts-fl_final.pth"
REFERENCE_DIR = SHARED / "reference"

if WEIGHTS.is_file():
    os.environ.setdefault("DALF_WEIGHTS", str(WEIGHTS))


def require(path: Path) -> Path:
    """Skip the test with a clear reason when a ../shared file is genuinely absent."""
    if not path.exists():
        pytest.skip(f"{path} is not there (tests expect ../shared beside the repo)")
    return path


@contextmanager
def made_once(tmp_path_factory, name: str) -> Iterator[Path]:
    """A folder ``name`` that every worker of this run shares (pytest-xdist runs the suite in
    several processes): the first to ask makes it while the others wait on its lock, then
    they find it made. Without xdist, a folder of this session's."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's folder, above each worker's own
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield root / name


@pytest.fixture(scope="session")
def tuning_file(tmp_path_factory) -> Path:
    """This machine's HardNet tuning, measured once per test run, in a private cache: each
    candidate timed once after its warm-up, not twice (which precision is fastest is not
    what the tests check, only that the tuning is read rather than measured again)."""
    from dalf_model import tuning

    with made_once(tmp_path_factory, "tuning") as cache:
        made = sorted(cache.glob("tuning-*.json"))
        if made:
            return made[0]
        cache.mkdir(exist_ok=True)  # a worker that failed to measure may have made it
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv("DALF_CACHE_DIR", str(cache))
            patch.setattr(tuning, "PROBE_ROUNDS", 1)
            return tuning.keep_in_cache()


MODEL_FIXTURES = {"weights_path", "extractor", "fast_extractor", "int8_extractor", "int8_hardnet_extractor", "tuning_file"}  # the tests that run the network


def _runs_the_network(item) -> bool:
    return bool(MODEL_FIXTURES & set(item.fixturenames))


@pytest.fixture(scope="session")
def openvino_models(tmp_path_factory, tuning_file) -> Path:
    """Where the run keeps DALF's OpenVINO models, made once (int8's quantisation takes
    under a minute) and read by every other test. Alone, the first test that needs them
    makes them; beside other workers, the first worker to run the network quantises them
    while the others wait, rather than each quantising its own."""
    with made_once(tmp_path_factory, "openvino") as models:
        if not models.is_dir():
            staging = tmp_path_factory.mktemp("quantising") / "openvino"
            staging.mkdir()
            if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1 and WEIGHTS.is_file() and _openvino_installed():
                cache = _fill_cache(tmp_path_factory.mktemp("quantising-cache"), tuning_file, staging)
                for precision in ("int8", "int8-hardnet"):
                    _load(WEIGHTS, cache, precision)
            os.replace(staging, models)
        return models


def _openvino_installed() -> bool:
    from dalf_model import openvino_runtime

    return openvino_runtime.openvino_available()


def _fill_cache(cache: Path, tuning_file: Path, openvino_models: Path) -> Path:
    """``cache`` with the session's tuning and int8 models in it."""
    shutil.copy(tuning_file, cache / tuning_file.name)
    (cache / "openvino").symlink_to(openvino_models, target_is_directory=True)
    return cache


@pytest.fixture(scope="session")
def session_cache(tmp_path_factory, tuning_file, openvino_models) -> Path:
    """The cache the session's extractors are loaded with (session fixtures are made before
    any test's ``private_cache``)."""
    return _fill_cache(tmp_path_factory.mktemp("session-cache"), tuning_file, openvino_models)


@pytest.fixture(autouse=True)
def private_cache(request, tmp_path_factory, monkeypatch):
    """Never touch the user's real cache directory. A test that runs the network starts
    with the session's HardNet tuning (measured once, a few seconds) and its int8 models, so
    that neither it nor its subprocesses measure or quantise again; the others never pay."""
    cache = tmp_path_factory.mktemp("cache")
    runs_the_network = _runs_the_network(request.node)
    if runs_the_network:
        _fill_cache(cache, request.getfixturevalue("tuning_file"), request.getfixturevalue("openvino_models"))
    monkeypatch.setenv("DALF_CACHE_DIR", str(cache))
    yield
    measured = list(cache.glob("tuning-*.json")) if not runs_the_network else []
    assert not measured, "this test ran the network (its tuning was measured, half a minute): ask for one of MODEL_FIXTURES, e.g. weights_path"


@pytest.fixture(scope="session")
def weights_path() -> Path:
    return require(WEIGHTS)


def _load(weights_path: Path, cache: Path, precision: str):
    """DALF in ``precision`` with ``cache`` as the user cache. An int8 precision quantised
    here (the run's first) is calibrated on 4 of the 10 bundled photos and their patches:
    the same code in 29 s rather than 49 on 2 cores, and what the int8 tests measure moved
    no more than rounding does (int8's keypoints within 1.5 px 98.1% vs 98.0% of the full
    calibration's, the bag's verified matches 0.991 vs 0.989 of float32's, the HardNet's
    median cosine 0.99957 vs 0.99963). The full calibration is what the benchmark measures."""
    from dalf_model import load_dalf, openvino_runtime

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("DALF_CACHE_DIR", str(cache))
        patch.setattr(openvino_runtime, "SKIMAGE_PHOTOS", openvino_runtime.SKIMAGE_PHOTOS[:3])
        patch.setattr(openvino_runtime, "SKLEARN_PHOTOS", openvino_runtime.SKLEARN_PHOTOS[:1])
        return load_dalf(weights_path, precision=precision)


@pytest.fixture(scope="session")
def extractor(weights_path, session_cache):
    return _load(weights_path, session_cache, "float32")


@pytest.fixture(scope="session")
def fast_extractor(weights_path, session_cache):
    return _load(weights_path, session_cache, "bfloat16")


@pytest.fixture(scope="session")
def int8_extractor(weights_path, session_cache):
    return _load(weights_path, session_cache, "int8")  # quantised into ``openvino_models`` if not yet


@pytest.fixture(scope="session")
def int8_hardnet_extractor(weights_path, session_cache):
    return _load(weights_path, session_cache, "int8-hardnet")


@pytest.fixture(scope="session")
def photo() -> np.ndarray:
    """A real 427 x 640 RGB photograph shipped with scikit-learn."""
    from sklearn.datasets import load_sample_image

    return load_sample_image("china.jpg")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A generated 3-object deformable dataset (3 views each, 1 distractor), 200 x 150."""
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset

    root = tmp_path_factory.mktemp("tiny")
    make_dataset(root, DatasetSpec(objects=3, views=3, distractors=1, size=(200, 150), seed=1))
    return root


@pytest.fixture
def read_only_storage(tmp_path):
    """A tmpfs to fill and then remount read-only, as an index on a DVD or a read-only share."""
    point = tmp_path / "media"
    point.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(point)], capture_output=True).returncode:
        pytest.skip("read-only storage needs permission to mount a tmpfs (root, privileged)")
    yield point
    subprocess.run(["umount", "-l", str(point)], capture_output=True)


@pytest.fixture(scope="session")
def local_ray():
    """One local Ray instance (2 CPUs) for the tests that need it, started by the first and
    shut down after the last (``pytest_runtest_teardown``: idle, its nine processes still
    took 6% of a core here). Distributed indexing and collections of shards use the
    instance this process has initialised, so Ray starts once for tests/test_distributed.py
    and tests/distributed/. Tests that kill Ray's workers or actors leave the instance up
    (Ray restarts them, or the code under test stops them); a test that needs Ray started
    afresh runs the command line in a subprocess, which starts its own."""
    ray = pytest.importorskip("ray")
    _start_ray(ray)
    yield ray
    ray.shutdown()


def _start_ray(ray) -> None:
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)


def _uses_ray(item) -> bool:
    return "local_ray" in item.fixturenames


def pytest_collection_modifyitems(items) -> None:
    """The order the workers take the tests in (pytest-xdist's ``--dist loadgroup`` hands the
    next test to whichever worker is free), so that no worker waits while another makes the
    run's tuning and int8 models (a minute and a half): first one test of int8, which makes
    them, while the other workers take the modules that never run the network; then the
    tests on the session's Ray instance, those on SIFT first, one after another in one
    worker (an xdist group), so that Ray starts once and stops after them (a group per
    module, two instances on the same two cores, measured no faster: 487-503 s against
    477-497 s); then the others. Each module's tests keep their order, and stay together
    but for the Ray tests' split."""
    on_ray = [item for item in items if _uses_ray(item)]
    for item in on_ray:
        item.add_marker(pytest.mark.xdist_group("ray"))
    modules_on_the_network = {item.path for item in items if _runs_the_network(item) and not _uses_ray(item)}
    first = next((item for item in items if "int8_extractor" in item.fixturenames), None)

    def place(item) -> int:
        if item is first:
            return 0
        if _uses_ray(item):
            return 3 if _runs_the_network(item) else 2
        return 4 if item.path in modules_on_the_network else 1

    items.sort(key=place)


_ray_stopped: list[bool] = []  # set once the hook below has stopped the session's instance


def pytest_runtest_setup(item) -> None:
    """Ray again for a test on it that the scheduler ran after the others had stopped it."""
    ray = sys.modules.get("ray")
    if _uses_ray(item) and _ray_stopped and ray is not None and not ray.is_initialized():
        _start_ray(ray)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item, nextitem):
    """Ray stops once the last test on it is done (the next one does not use it), after
    that test's fixtures are torn down (a collection's actors are stopped on Ray)."""
    torn_down = yield
    ray = sys.modules.get("ray")
    if _uses_ray(item) and (nextitem is None or not _uses_ray(nextitem)) and ray is not None and ray.is_initialized():
        ray.shutdown()
        _ray_stopped.append(True)
    return torn_down
