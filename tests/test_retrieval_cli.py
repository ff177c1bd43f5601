"""index / query / info / remove through the command line."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from dalf_retrieval.samples import make_sample_collection as make_collection
from dalf_retrieval.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def indexed(tmp_path_factory, weights_path):
    db = tmp_path_factory.mktemp("db")
    make_collection(db, objects_per_photo=2, views=2)
    index_dir = tmp_path_factory.mktemp("idx") / "index"
    result = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--vocab-size", "30", "--sample", "1500", "-q"])
    assert result.exit_code == 0, result.output
    assert "8 indexed, 0 unchanged, 0 skipped, 0 removed" in result.stdout
    return db, index_dir


def test_query_text_and_json(indexed):
    db, index_dir = indexed
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "-k", "20", "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    rank, score, verified, word, path, label = lines[0].split()
    assert len(lines) == 8 and (rank, word, path, label) == ("1", "matches", "flower_1/view0.png", "[flower_1]")
    assert float(score) == pytest.approx(int(verified) + 1.0, abs=1e-4)
    plain = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--rerank", "0", "--index-dir", str(index_dir)])
    assert plain.stdout.splitlines()[0].split() == ["1", "1.0000", "flower_1/view0.png", "[flower_1]"]
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "-k", "2", "--json", "--index-dir", str(index_dir)])
    hits = json.loads(result.stdout)
    assert [h["rank"] for h in hits] == [1, 2] and hits[0]["verified"] > hits[1]["verified"]
    assert set(hits[0]) == {"rank", "id", "score", "verified", "path", "label"}
    assert hits[0]["path"] == "flower_1/view0.png" and hits[0]["label"] == "flower_1"
    expanded = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--expand", "--json", "--index-dir", str(index_dir)])
    assert expanded.exit_code == 0, expanded.output
    hits = json.loads(expanded.stdout)
    assert hits[0]["path"] == "flower_1/view0.png" and len(hits) == 8 and all(h["verified"] is not None for h in hits)


def test_info(indexed):
    _, index_dir = indexed
    result = runner.invoke(app, ["info", "--json", "--index-dir", str(index_dir)])
    summary = json.loads(result.stdout)
    assert summary["images"] == 8 and summary["labels"] == 4 and summary["vocabulary"] == 30
    assert summary["encoding"] == "sqrt-tfidf" and summary["disk_bytes"] > 0
    from dalf_model.extractor import resolve_precision

    assert summary["precision"] == resolve_precision("auto")  # resolved when the index is created
    text = runner.invoke(app, ["info", "--index-dir", str(index_dir)]).stdout
    assert "images" in text and "weights_sha256" in text


@pytest.mark.parametrize(
    "args, message",
    [
        (["query", "{db}/flower_1/view0.png", "--index-dir", "{tmp}/none"], "no index here"),
        (["query", "{tmp}/missing.png", "--index-dir", "{index}"], "missing.png: no such file"),
        (["query", "{db}/flower_1/view0.png", "-k", "0", "--index-dir", "{index}"], "-k must be positive"),
        (["index", "{tmp}/nothing", "--index-dir", "{tmp}/new"], "nothing: not a directory"),
        (["index", "{db}", "--index-dir", "{index}", "--vocab-size", "12"], "built with vocab_size=30"),
        (["remove", "nope.png", "--index-dir", "{index}"], "not in the index: nope.png"),
        (["query", "{db}/flower_1/view0.png", "--expand", "--rerank", "0", "--index-dir", "{index}"], "--expand needs re-ranking"),
    ],
)
def test_errors_are_one_line(indexed, tmp_path, args, message):
    db, index_dir = indexed
    args = [a.format(db=db, tmp=tmp_path, index=index_dir) for a in args]
    result = runner.invoke(app, args)
    assert result.exit_code == 1
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_remove_then_query(indexed, tmp_path):
    import shutil

    db, index_dir = indexed
    copy = tmp_path / "idx"
    shutil.copytree(index_dir, copy)
    result = runner.invoke(app, ["remove", str(db / "china_0" / "view0.png"), "--index-dir", str(copy)])
    assert result.exit_code == 0 and "1 removed" in result.stdout
    hits = json.loads(runner.invoke(app, ["query", str(db / "china_0" / "view0.png"), "--json", "--index-dir", str(copy)]).stdout)
    assert "china_0/view0.png" not in [h["path"] for h in hits] and len(hits) == 7


def test_exif_orientation_is_applied(weights_path, tmp_path, photo):
    """A JPEG whose EXIF says 'rotate 90' is indexed as displayed: its stored size is the
    rotated one, and querying with the upright pixels finds it."""
    db = tmp_path / "db" / "obj"
    db.mkdir(parents=True)
    upright = photo[:320, :400]
    stored = np.ascontiguousarray(np.rot90(upright, k=1))  # what the camera wrote
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation: rotate 90 clockwise to display
    Image.fromarray(stored).save(db / "rotated.jpg", quality=95, exif=exif)
    cv2.imwrite(str(db / "other.png"), cv2.cvtColor(photo[100:420, 240:640], cv2.COLOR_RGB2BGR))
    index_dir = tmp_path / "idx"
    result = runner.invoke(app, ["index", str(tmp_path / "db"), "--index-dir", str(index_dir), "--vocab-size", "20", "--sample", "1000", "-q"])
    assert result.exit_code == 0, result.output
    import sqlite3

    row = sqlite3.connect(index_dir / "index.sqlite").execute(
        "select width, height from images where path = 'obj/rotated.jpg'"
    ).fetchone()
    assert row == (400, 320)
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(upright, cv2.COLOR_RGB2BGR))
    hits = json.loads(runner.invoke(app, ["query", str(tmp_path / "q.png"), "--json", "--index-dir", str(index_dir)]).stdout)
    assert hits[0]["path"] == "obj/rotated.jpg"


def test_index_and_query_with_another_method(indexed, tmp_path):
    db, _ = indexed
    index_dir = tmp_path / "orb_index"
    result = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--method", "orb", "--vocab-size", "30", "--sample", "1500", "-q"])
    assert result.exit_code == 0, result.output
    summary = json.loads(runner.invoke(app, ["info", "--json", "--index-dir", str(index_dir)]).stdout)
    assert summary["method"] == "orb" and summary["method_identity"].startswith("opencv") and "weights_sha256" not in summary
    hits = json.loads(runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--json", "-k", "1", "--index-dir", str(index_dir)]).stdout)
    assert hits[0]["path"] == "flower_1/view0.png"
    again = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--method", "sift", "-q"])
    assert again.exit_code == 1 and "built with method=orb" in again.output
    bad = runner.invoke(app, ["index", str(db), "--index-dir", str(tmp_path / "x"), "--method", "surf", "-q"])
    assert bad.exit_code == 1 and "unknown method 'surf'" in bad.output


def test_query_explain_writes_match_pictures(indexed, tmp_path):
    db, index_dir = indexed
    out = tmp_path / "why"
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "-k", "3", "--explain", str(out), "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    pictures = sorted(p.name for p in out.glob("*.png"))
    assert pictures == ["01_flower_1_view0.png", "02_flower_1_view1.png", pictures[2]] and len(pictures) == 3
    assert cv2.imread(str(out / pictures[0])) is not None
