"""What every test that runs the network starts from, made once per test run in a folder the
run's processes share: the CPU's HardNet tuning (measured, about half a minute) and DALF's
OpenVINO models (int8's quantisation, under a minute).

Under pytest-xdist the first worker starts ``python tests/helpers/shared_models.py ROOT`` in
the background at the start of the run, so the models are made while the workers run tests
that need no network; a fixture that needs them waits on their lock, or makes them itself if
it comes first. Alone (one process), the first test that needs them makes them.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
QUANTISED = ("int8", "int8-hardnet")  # the precisions whose models are made ahead


@contextmanager
def made_once(root: Path, name: str) -> Iterator[Path]:
    """``root / name``, held under its lock: the first process to ask makes it, the others
    wait and then find it made."""
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield root / name


@contextmanager
def cache_at(cache: Path) -> Iterator[None]:
    """``DALF_CACHE_DIR`` set to ``cache`` for a block."""
    before = os.environ.get("DALF_CACHE_DIR")
    os.environ["DALF_CACHE_DIR"] = str(cache)
    try:
        yield
    finally:
        if before is None:
            del os.environ["DALF_CACHE_DIR"]
        else:
            os.environ["DALF_CACHE_DIR"] = before


def fill_cache(cache: Path, tuning_file: Path, openvino_models: Path) -> Path:
    """``cache`` with the run's tuning and OpenVINO models in it."""
    shutil.copy(tuning_file, cache / tuning_file.name)
    (cache / "openvino").symlink_to(openvino_models, target_is_directory=True)
    return cache


def tuning_file(root: Path) -> Path:
    """The run's tuning file (``tuning-*.json`` in ``root / "tuning"``), measured if not yet."""
    from dalf_model import tuning

    with made_once(root, "tuning") as folder:
        made = sorted(folder.glob("tuning-*.json"))
        if made:
            return made[0]
        folder.mkdir(exist_ok=True)  # a process that failed to measure may have made it
        with cache_at(folder):
            return tuning.keep_in_cache()


def openvino_models(root: Path, tuning: Path, weights: Path | None) -> Path:
    """The run's OpenVINO models folder (``root / "openvino"``), made now if not yet: with
    int8's models quantised in it from ``weights`` (if OpenVINO is installed), or empty
    without them, to be filled by the first test that converts a network."""
    from dalf_model import load_dalf, openvino_runtime

    with made_once(root, "openvino") as models:
        if not models.is_dir():
            staging = Path(tempfile.mkdtemp(dir=root, prefix="openvino-"))
            if weights is not None and openvino_runtime.openvino_available():
                cache = fill_cache(Path(tempfile.mkdtemp(dir=root, prefix="cache-")), tuning, staging)
                with cache_at(cache):
                    for precision in QUANTISED:
                        load_dalf(weights, precision=precision)
            os.replace(staging, models)
        return models


def prepare_in_background(root: Path, weights: Path) -> None:
    """Start making the run's tuning and int8 models in another process (its output in
    ``root / "prepare.log"``), so that the tests that need no network run meanwhile."""
    import subprocess

    with open(root / "prepare.log", "w") as log:
        subprocess.Popen([sys.executable, __file__, str(root), str(weights)], stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT)


if __name__ == "__main__":
    run, weights = Path(sys.argv[1]), Path(sys.argv[2])
    openvino_models(run, tuning_file(run), weights)
