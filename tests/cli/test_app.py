"""The command line through typer's CliRunner."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app

runner = CliRunner()


@pytest.fixture
def photo_file(photo, tmp_path):
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    return path


def test_every_command_has_help():
    for command in app.registered_commands:
        assert command.callback.__doc__, f"{command.name} has no help"
        result = runner.invoke(app, [command.name or command.callback.__name__.replace("_", "-"), "--help"])
        assert result.exit_code == 0


def test_every_argument_and_option_has_a_placeholder_and_help():
    """--help names what each value is (IMAGE, DIR, N, PATH, ...), never a bare type."""
    from typer.main import get_command

    for name, command in get_command(app).commands.items():
        for param in command.params:
            assert param.help, f"{name} {param.opts[0]}: no help"
            assert getattr(param, "is_flag", False) or param.metavar, f"{name} {param.opts[0]}: no placeholder"


def test_help_pages_show_placeholders_not_python_types():
    """Flags take no value and show none; arguments show their placeholder (#20, item 7)."""
    pages = [["--help"]] + [[name, "--help"] for name in get_command_names()]
    for page in pages:
        result = runner.invoke(app, page, env={"COLUMNS": "200"})
        assert result.exit_code == 0, page
        for form in ("<bool>", "list[", "<path>", "<int>", "<str>"):
            assert form not in result.output, f"{' '.join(page)}: {form!r} in\n{result.output}"
        assert not re.search(r"\{[A-Z_]+\}", result.output), f"{' '.join(page)}: {{ARG}} in\n{result.output}"


def get_command_names() -> list[str]:
    from typer.main import get_command

    return sorted(get_command(app).commands)


def test_extract_writes_npz_and_json(weights_path, photo_file, tmp_path):
    out = tmp_path / "f.npz"
    result = runner.invoke(app, ["extract", str(photo_file), "-k", "50", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["keypoints"] == 50 and summary["width"] == 640 and summary["height"] == 427
    stored = np.load(out)
    assert stored["descriptors"].shape == (50, 128) and stored["keypoints"].shape == (50, 2)


def test_extract_bad_file_is_one_line_error(weights_path, tmp_path):
    result = runner.invoke(app, ["extract", str(tmp_path / "missing.png")])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0
    assert "missing.png: cannot read file" in result.output
    assert "Traceback" not in result.output


def test_extract_wrong_mask_size(weights_path, photo_file, tmp_path):
    cv2.imwrite(str(tmp_path / "m.png"), np.zeros((10, 10), np.uint8))
    result = runner.invoke(app, ["extract", str(photo_file), "--mask", str(tmp_path / "m.png")])
    assert result.exit_code == 1 and "m.png: mask is 10 x 10 pixels" in result.output


def test_bench_extract_reports_machine_modes_and_profile(weights_path):
    result = runner.invoke(
        app, ["bench-extract", "--width", "96", "--height", "64", "--repeats", "1", "--modes", "literal,float32", "--profile"]
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("CPU: ") and "ISA:" in lines[0]
    assert "ATen kernels:" in lines[1] and "oneDNN:" in lines[1] and "threads" in lines[1]
    assert "auto precision here:" in lines[2]
    rows = {line.split()[0]: line.split() for line in lines[4:6]}
    assert set(rows) == {"literal", "float32"} and rows["literal"][-1] == "1.00x"
    assert "per-stage profile, float32" in result.stdout and "polar HardNet" in result.stdout
    total = next(line for line in lines if line.startswith("total"))
    assert float(total.split()[3]) > 0  # GFLOP counted


def test_bench_extract_unknown_mode_is_one_line_error():
    result = runner.invoke(app, ["bench-extract", "--modes", "float32,int4"])
    assert result.exit_code == 1 and "unknown mode int4" in result.output


def test_the_progress_bar_names_each_stage_after_the_images():
    from dalf_retrieval.cli.app import progress_bar
    from dalf_retrieval.results import Stage

    bar, update = progress_bar("indexing", quiet=True)
    update(8, 8, "flower_0/view0.png")
    (task,) = bar.tasks
    assert (task.description, task.completed, task.total) == ("indexing", 8, 8) and "img/s" in task.fields["rate"]
    update(0, 0, Stage("training the vocabulary"))  # not counted: a pulse, not 0 of 0
    assert (task.description, task.total, task.fields["rate"]) == ("training the vocabulary", None, "")
    update(3, 8, Stage("linking the views of each object"))
    assert (task.description, task.completed, task.total) == ("linking the views of each object", 3, 8)
