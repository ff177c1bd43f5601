"""Shared fixtures: where ../shared lives, the released weights, and a private cache dir.

The tests mirror the packages (``tests/model`` for ``dalf_model``, ``tests/index`` for
``dalf_retrieval.index``, ...); helpers they share are in ``tests/helpers``."""

from __future__ import annotations

import os
import shutil
import subprocess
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


@pytest.fixture(scope="session")
def tuning_file(tmp_path_factory) -> Path:
    """This machine's HardNet tuning, measured once per test session, in a private cache."""
    from dalf_model import tuning

    cache = tmp_path_factory.mktemp("tuning")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("DALF_CACHE_DIR", str(cache))
        return tuning.keep_in_cache()


MODEL_FIXTURES = {"weights_path", "extractor", "fast_extractor", "tuning_file"}  # the tests that run the network


@pytest.fixture(autouse=True)
def private_cache(request, tmp_path_factory, monkeypatch):
    """Never touch the user's real cache directory. A test that runs the network starts
    with the session's HardNet tuning (measured once, a few seconds), so that neither it nor
    its subprocesses measure it again; the others never pay for it."""
    cache = tmp_path_factory.mktemp("cache")
    if MODEL_FIXTURES & set(request.fixturenames):
        tuning_file = request.getfixturevalue("tuning_file")
        shutil.copy(tuning_file, cache / tuning_file.name)
    monkeypatch.setenv("DALF_CACHE_DIR", str(cache))


@pytest.fixture(scope="session")
def weights_path() -> Path:
    return require(WEIGHTS)


@pytest.fixture(scope="session")
def extractor(weights_path):
    from dalf_model import load_dalf

    return load_dalf(weights_path)


@pytest.fixture(scope="session")
def fast_extractor(weights_path):
    from dalf_model import load_dalf

    return load_dalf(weights_path, precision="bfloat16")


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
