"""``dalf-retrieve train``: the figures and summary it prints, one-line errors, an --out it
will not overwrite, and Ctrl-C saving a checkpoint that --resume takes up."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
import torch
from typer.testing import CliRunner

from dalf_model.train.checkpoint import load_checkpoint
from dalf_retrieval.cli import app

pytestmark = pytest.mark.slow  # training runs in subprocesses

runner = CliRunner()
TINY = ["--size", "64", "--batch", "1", "--validation-pairs", "2"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    from sklearn.datasets import load_sample_image

    folder = tmp_path_factory.mktemp("photos")
    small = cv2.resize(load_sample_image("flower.jpg"), (160, 107), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(folder / "flower.png"), small[:, :, ::-1])
    return folder


def test_train_prints_the_figures_and_a_summary(photos, tmp_path, weights_path):
    out = tmp_path / "tuned.pth"
    result = runner.invoke(app, ["train", str(photos), "--out", str(out), "--steps", "2", "--validate-every", "1", *TINY])
    assert result.exit_code == 0, result.output
    text = result.output
    assert "from released, lr 1e-05, BatchNorm statistics frozen" in text
    assert all(f"step {n}: MS " in text for n in (0, 1, 2)) and "on 2 validation pairs" in text
    assert "2/2 steps, median s/step on cpu: stage 1 " in text and ", stage 2 " in text
    assert "validation, step 0 -> 2: MS " in text and "over the pairs)" in text
    again = runner.invoke(app, ["train", str(photos), "--out", str(out), "--steps", "2", *TINY])
    assert again.exit_code == 1 and "already exists; --resume continues that run" in again.output
    finished = runner.invoke(app, ["train", str(photos), "--out", str(out), "--resume"])
    assert finished.exit_code == 0 and "all 2 steps of this run are done" in finished.output
    figure = runner.invoke(app, ["validate", str(photos), "--weights", str(out), "--pairs", "2", "--size", "64"])
    assert figure.exit_code == 0, figure.output


@pytest.mark.parametrize("arguments, message", [
    (["--stage", "3"], "stages must be one of both, 1, 2"),
    (["--init", "imagenet"], "init must be one of released, scratch"),
    (["--steps", "0"], "must be at least 1"),
    *([] if torch.cuda.is_available() else [(["--device", "cuda"], "no CUDA device is available here")]),
])
def test_bad_options_are_one_line_errors(photos, tmp_path, arguments, message):
    result = runner.invoke(app, ["train", str(photos), "--out", str(tmp_path / "x.pth"), *arguments, *TINY])
    assert result.exit_code == 1 and message in result.output and len(result.output.strip().splitlines()) == 1, result.output
    assert not (tmp_path / "x.pth").exists()


def test_a_folder_without_photos(tmp_path):
    (tmp_path / "empty").mkdir()
    result = runner.invoke(app, ["train", str(tmp_path / "empty"), "--out", str(tmp_path / "x.pth")])
    assert result.exit_code == 1 and "no images" in result.output and "found for training" in result.output


def test_ctrl_c_saves_a_checkpoint_that_resume_takes_up(photos, tmp_path, tuning_file):
    out, log = tmp_path / "run.pth", tmp_path / "stderr.txt"  # tuning_file: the run's validation reads it, not measures it
    command = [sys.executable, "-m", "dalf_retrieval", "train", str(photos), "--out", str(out), "--steps", "1000",
               "--init", "scratch", "--checkpoint-every", "0", "--validate-every", "0", *TINY]
    with open(log, "wb") as stderr:
        # its own session: nothing the child (or anything signalling its group) does reaches the test's process
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=stderr, start_new_session=True)
        try:
            deadline = time.monotonic() + 120
            while "step 0: MS" not in log.read_text():  # the handler is in place once training starts
                assert process.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
            process.send_signal(signal.SIGINT)
            stdout, _ = process.communicate(timeout=60)
        finally:
            if process.poll() is None:
                process.kill()
    assert process.returncode == 130, log.read_text()
    assert "stopped at step" in log.read_text() and "--resume goes on" in log.read_text()
    step = load_checkpoint(out)[1].step
    assert 1 <= step < 1000 and f"{step}/1000 steps" in stdout.decode()
