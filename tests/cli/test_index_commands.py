"""index / query / info / remove through the command line.

The commands are tested on SIFT and ORB indexes (the command line makes the index's method
by name; a few milliseconds an image). DALF, the default method, runs in one index built
once: the end-to-end test and the tests of what only DALF has (--weights, its size limit)."""

from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from dalf_retrieval.samples import make_sample_collection as make_collection
from dalf_retrieval.cli import app
from dalf_retrieval.engine import IndexConfig, RetrievalEngine

runner = CliRunner()


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    db = tmp_path_factory.mktemp("db")
    make_collection(db, objects_per_photo=2, views=2)
    return db


@pytest.fixture(scope="module")
def indexed(collection, tmp_path_factory):
    """A SIFT index of the collection, built once through the command line."""
    index_dir = tmp_path_factory.mktemp("idx") / "index"
    result = runner.invoke(app, ["index", str(collection), "--index-dir", str(index_dir), "--method", "sift",
                                 "--vocab-size", "30", "--sample", "1500", "-q"])
    assert result.exit_code == 0, result.output
    assert "8 indexed, 0 unchanged, 0 skipped, 0 gone from disk" in result.stdout
    return collection, index_dir


@pytest.fixture(scope="module")
def dalf_indexed(collection, tmp_path_factory, weights_path, session_cache):
    """A DALF index of the collection built as a user builds one: no --method, no --precision
    (auto); once, with the session's tuning and int8 models."""
    index_dir = tmp_path_factory.mktemp("dalf-idx") / "index"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("DALF_CACHE_DIR", str(session_cache))  # a module fixture is made before the test's private cache
        result = runner.invoke(app, ["index", str(collection), "--index-dir", str(index_dir), "--vocab-size", "30", "--sample", "1500", "-q"])
    assert result.exit_code == 0, result.output
    assert "8 indexed, 0 unchanged, 0 skipped, 0 gone from disk" in result.stdout
    return collection, index_dir


def test_index_and_query_with_dalf_the_default(dalf_indexed, weights_path):
    """End to end with the default method: the right hit first and confident; the index
    records DALF, the precision auto resolved to when it was created, and the weights."""
    from dalf_model.precisions import resolve_precision

    db, index_dir = dalf_indexed
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "-k", "3", "--json", "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    hits = json.loads(result.stdout)["hits"]
    assert hits[0]["path"] == "flower_1/view0.png" and hits[0]["confident"] is True and hits[0]["significance"] > 8
    assert hits[1]["label"] == "flower_1" and hits[0]["verified"] > hits[1]["verified"]  # the object's other view next
    summary = json.loads(runner.invoke(app, ["info", "--json", "--index-dir", str(index_dir)]).stdout)
    assert summary["method"] == "dalf" and summary["images"] == 8
    assert summary["precision"] == resolve_precision("auto")  # resolved when the index is created
    assert len(summary["weights_sha256"]) == 64 and summary["method_identity"] == summary["weights_sha256"]
    text = runner.invoke(app, ["info", "--index-dir", str(index_dir)]).stdout
    assert "weights_sha256" in text


def test_query_says_when_nothing_is_confident(indexed, tmp_path):
    db, index_dir = indexed
    noise = np.random.default_rng(0).integers(0, 256, (192, 256, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "noise.png"), cv2.GaussianBlur(noise, (0, 0), 1.5))
    result = runner.invoke(app, ["query", str(tmp_path / "noise.png"), "-k", "3", "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("no confident match") and len(lines) == 5 and all(" weak " in line for line in lines[2:])
    assert lines[1].split() == ["rank", "score", "verified", "sig", "hit", "path", "[label]"]
    only = runner.invoke(app, ["query", str(tmp_path / "noise.png"), "--confident-only", "--json", "--index-dir", str(index_dir)])
    assert json.loads(only.stdout)["hits"] == []
    found = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--confident-only", "--json", "--index-dir", str(index_dir)])
    hits = json.loads(found.stdout)["hits"]
    assert hits and all(h["confident"] for h in hits) and hits[0]["path"] == "flower_1/view0.png"
    refused = runner.invoke(app, ["query", str(tmp_path / "noise.png"), "--confident-only", "--rerank", "0", "--index-dir", str(index_dir)])
    assert refused.exit_code != 0 and "confident_only needs rerank > 0" in refused.output


def test_a_too_small_query_in_a_batch_is_named(dalf_indexed, tmp_path):
    db, index_dir = dalf_indexed  # the limit is DALF's
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.full((18, 24, 3), 128, np.uint8))
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), str(tiny), "-q", "--index-dir", str(index_dir)])
    assert result.exit_code == 1
    assert f"{tiny}: image of 24 x 18 pixels is too small for DALF (at least 32 per side)" in result.stderr
    assert "1 of 2 queries failed" in result.stderr


def test_query_text_and_json(indexed):
    db, index_dir = indexed
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "-k", "20", "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert lines[0].split() == ["rank", "score", "verified", "sig", "hit", "path", "[label]"]  # a header, then a line per hit
    rank, score, verified, significance, confident, path, label = lines[1].split()
    assert len(lines) == 9 and (rank, path, label) == ("1", "flower_1/view0.png", "[flower_1]")
    assert float(score) == pytest.approx(int(verified) + 1.0, abs=1e-4)
    assert confident == "confident" and float(significance) > 8
    assert all(line.split()[4] in ("confident", "weak") for line in lines[1:])
    plain = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--rerank", "0", "--index-dir", str(index_dir)])
    assert [line.split() for line in plain.stdout.splitlines()[:2]] == [
        ["rank", "score", "path", "[label]"], ["1", "1.0000", "flower_1/view0.png", "[flower_1]"]]
    result = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "-k", "2", "--json", "--index-dir", str(index_dir)])
    (line,) = result.stdout.splitlines()  # JSON Lines: one object per query
    answer = json.loads(line)
    hits = answer["hits"]
    assert answer["query"] == str(db / "flower_1" / "view0.png")
    assert [h["rank"] for h in hits] == [1, 2] and hits[0]["verified"] > hits[1]["verified"]
    assert set(hits[0]) == {"rank", "id", "score", "verified", "significance", "confident", "path", "absolute_path", "label"}
    assert hits[0]["confident"] is True and hits[0]["significance"] > 8
    assert hits[0]["path"] == "flower_1/view0.png" and hits[0]["label"] == "flower_1"
    assert hits[0]["absolute_path"] == str(db.resolve() / "flower_1" / "view0.png")
    expanded = runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--expand", "--json", "--index-dir", str(index_dir)])
    assert expanded.exit_code == 0, expanded.output
    hits = json.loads(expanded.stdout)["hits"]
    assert hits[0]["path"] == "flower_1/view0.png" and len(hits) == 8 and all(h["verified"] is not None for h in hits)


def test_info(indexed):
    _, index_dir = indexed
    result = runner.invoke(app, ["info", "--json", "--index-dir", str(index_dir)])
    summary = json.loads(result.stdout)
    assert summary["images"] == 8 and summary["labels"] == 4 and summary["vocabulary"] == 30 and summary["removed"] == 0
    assert summary["vocab_size"] == 30 and summary["sample"] == 1500 and summary["top_k"] == 1024  # numbers, not text
    assert summary["encoding"] == "sqrt-tfidf" and summary["disk_bytes"] > 0
    assert summary["method"] == "sift" and summary["precision"] == "float32" and "weights_sha256" not in summary
    text = runner.invoke(app, ["info", "--index-dir", str(index_dir)]).stdout
    assert "images" in text and "method_identity" in text


@pytest.mark.parametrize(
    "args, message",
    [
        (["query", "{db}/flower_1/view0.png", "--index-dir", "{tmp}/none"], "no index here"),
        (["query", "{tmp}/missing.png", "--index-dir", "{index}"], "missing.png: no such file"),
        (["index", "{tmp}/nothing", "--index-dir", "{tmp}/new"], "nothing: not a directory"),
        (["index", "{db}", "--index-dir", "{index}", "--vocab-size", "12"], "built with vocab_size=30"),
        (["remove", "nope.png", "--index-dir", "{index}"], "not in the index: nope.png"),
        (["query", "{db}/flower_1/view0.png", "--expand", "--rerank", "0", "--index-dir", "{index}"], "expand needs rerank > 0"),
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
    hits = json.loads(runner.invoke(app, ["query", str(db / "china_0" / "view0.png"), "--json", "--index-dir", str(copy)]).stdout)["hits"]
    assert "china_0/view0.png" not in [h["path"] for h in hits] and len(hits) == 7


def test_exif_orientation_is_applied(tmp_path, photo):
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
    result = runner.invoke(app, ["index", str(tmp_path / "db"), "--index-dir", str(index_dir), "--method", "sift",
                                 "--vocab-size", "20", "--sample", "1000", "-q"])
    assert result.exit_code == 0, result.output
    import sqlite3

    row = sqlite3.connect(index_dir / "index.sqlite").execute(
        "select width, height from images where path = 'obj/rotated.jpg'"
    ).fetchone()
    assert row == (400, 320)
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(upright, cv2.COLOR_RGB2BGR))
    hits = json.loads(runner.invoke(app, ["query", str(tmp_path / "q.png"), "--json", "--index-dir", str(index_dir)]).stdout)["hits"]
    assert hits[0]["path"] == "obj/rotated.jpg"


def test_index_and_query_with_another_method(indexed, tmp_path):
    db, _ = indexed
    index_dir = tmp_path / "orb_index"
    result = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--method", "orb", "--vocab-size", "30", "--sample", "1500", "-q"])
    assert result.exit_code == 0, result.output
    summary = json.loads(runner.invoke(app, ["info", "--json", "--index-dir", str(index_dir)]).stdout)
    assert summary["method"] == "orb" and summary["method_identity"].startswith("opencv") and "weights_sha256" not in summary
    hits = json.loads(runner.invoke(app, ["query", str(db / "flower_1" / "view0.png"), "--json", "-k", "1", "--index-dir", str(index_dir)]).stdout)["hits"]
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


def test_explain_names_each_querys_folder_visibly_and_uniquely(indexed, tmp_path, monkeypatch):
    db, index_dir = indexed
    queries = tmp_path / "queries"
    queries.mkdir()
    shutil.copy(db / "flower_0" / "view0.png", queries / ".view0.png")  # a hidden file's folder is not hidden
    monkeypatch.chdir(queries)  # relative paths up and down: "../db/..." once made a hidden ".._db_..." folder
    images = [os.path.relpath(db / "flower_1" / "view0.png", queries), os.path.relpath(db / "flower_0" / "view0.png", queries), ".view0.png"]
    result = runner.invoke(app, ["query", *images, "-k", "2", "--explain", str(tmp_path / "why"), "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "why").iterdir()) == ["view0", "view0-2", "view0-3"]  # in the queries' order
    assert sorted(p.name for p in (tmp_path / "why" / "view0").iterdir())[0] == "01_flower_1_view0.png"


@pytest.fixture
def orb_indexed(tmp_path):
    """A fresh ORB index (quick to build) of a small collection with an image at its root."""
    db = tmp_path / "db"
    make_collection(db, objects_per_photo=2, views=2)
    cv2.imwrite(str(db / "loose.png"), cv2.imread(str(db / "china_0" / "view0.png"))[:, ::-1])
    index_dir = tmp_path / "idx"
    result = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--method", "orb", "--vocab-size", "20", "--sample", "1000", "-q"])
    assert result.exit_code == 0, result.output
    return db, index_dir


def test_batch_queries_give_one_json_line_each_and_go_on_after_a_failure(orb_indexed, tmp_path):
    db, index_dir = orb_indexed
    (db / "china_0" / "view0.mask.png").write_bytes(b"")  # a mask file is never a query (an unreadable one fails its image)
    (tmp_path / "bad.png").write_text("not an image")
    result = runner.invoke(app, ["query", str(db / "china_1"), str(tmp_path / "bad.png"), str(tmp_path / "missing.png"),
                                 str(db / "loose.png"), "-k", "2", "--json", "--index-dir", str(index_dir)])
    assert result.exit_code == 1
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [line["query"] for line in lines] == [str(db / "china_1" / "view0.png"), str(db / "china_1" / "view1.png"),
                                                 str(tmp_path / "bad.png"), str(tmp_path / "missing.png"), str(db / "loose.png")]
    assert lines[0]["hits"][0]["path"] == "china_1/view0.png" and len(lines[0]["hits"]) == 2
    assert lines[2] == {"query": str(tmp_path / "bad.png"), "error": "not a readable image"}
    assert lines[3] == {"query": str(tmp_path / "missing.png"), "error": "no such file"}
    assert lines[4]["hits"][0] | {"score": 0, "id": 0, "verified": 0, "significance": 0} == {
        "rank": 1, "id": 0, "score": 0, "verified": 0, "significance": 0, "confident": True, "path": "loose.png",
        "absolute_path": str(db.resolve() / "loose.png"), "label": "loose.png"}
    assert "bad.png: not a readable image" in result.stderr and "2 of 5 queries failed" in result.stderr
    text = runner.invoke(app, ["query", str(db / "china_1"), "-k", "1", "--index-dir", str(index_dir), "-q"])
    assert text.exit_code == 0 and text.stderr == ""
    out = text.stdout.splitlines()
    assert out == [f"==> {db / 'china_1' / 'view0.png'} <==", out[1], out[2], "", f"==> {db / 'china_1' / 'view1.png'} <==", out[1], out[6]]
    assert out[1].split()[0] == "rank" and out[2].split()[-2:] == ["china_1/view0.png", "[china_1]"]
    empty = tmp_path / "empty"
    empty.mkdir()
    nothing = runner.invoke(app, ["query", str(empty), "--index-dir", str(index_dir)])
    assert nothing.exit_code == 1 and f"{empty}: no images in this folder" in nothing.stderr
    several = runner.invoke(app, ["query", str(db / "china_1"), "--mask", str(db / "loose.png"), "--index-dir", str(index_dir)])
    assert several.exit_code == 1 and "--mask goes with one query image" in several.output


def test_exclude_self_still_gives_k_results(orb_indexed, tmp_path):
    db, index_dir = orb_indexed
    copy = tmp_path / "copy.png"
    copy.write_bytes((db / "china_0" / "view0.png").read_bytes())
    result = runner.invoke(app, ["query", str(db / "china_0" / "view0.png"), str(copy), "-k", "3", "--exclude-self", "--json", "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    for line in result.stdout.splitlines():
        hits = json.loads(line)["hits"]
        assert len(hits) == 3 and "china_0/view0.png" not in [h["path"] for h in hits] and hits[0]["path"] == "china_0/view1.png"


def test_list_streams_what_is_indexed(orb_indexed):
    db, index_dir = orb_indexed
    result = runner.invoke(app, ["list", "--json", "--index-dir", str(index_dir)])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["id"] for r in rows] == list(range(1, 10))
    assert set(rows[0]) == {"id", "path", "absolute_path", "label", "keypoints", "width", "height", "indexed_at"}
    assert rows[0]["path"] == "china_0/view0.png" and rows[0]["absolute_path"] == str(db.resolve() / "china_0" / "view0.png")
    assert rows[-1]["label"] == "loose.png" and type(rows[0]["keypoints"]) is int and rows[0]["indexed_at"].endswith("+00:00")
    text = runner.invoke(app, ["list", "--index-dir", str(index_dir)]).stdout.splitlines()
    assert len(text) == 9 and text[0].split()[0] == "1" and text[0].split()[-2:] == ["china_0/view0.png", "[china_0]"]


def test_remove_sticks_until_restored(orb_indexed):
    db, index_dir = orb_indexed
    removed = runner.invoke(app, ["remove", str(db / "loose.png"), "china_1/view0.png", "--index-dir", str(index_dir)])
    assert removed.exit_code == 0 and removed.stdout.startswith("2 removed")
    twice = runner.invoke(app, ["remove", str(db / "loose.png"), "--index-dir", str(index_dir)])
    assert twice.exit_code == 1 and f"not in the index: {db / 'loose.png'} (removed earlier; restore brings it back)" in twice.output
    again = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "-q"])
    assert again.exit_code == 0 and again.stdout.startswith("0 indexed, 7 unchanged, 0 skipped, 0 gone from disk, 2 excluded in ")
    listed = runner.invoke(app, ["list", "--removed", "--index-dir", str(index_dir)]).stdout.splitlines()
    assert [line.split()[-1] for line in listed] == [str(db.resolve() / "china_1" / "view0.png"), str(db.resolve() / "loose.png")]
    info = json.loads(runner.invoke(app, ["info", "--json", "--index-dir", str(index_dir)]).stdout)
    assert info["images"] == 7 and info["removed"] == 2
    restored = runner.invoke(app, ["restore", str(db / "loose.png"), "--index-dir", str(index_dir), "-q"])
    assert restored.exit_code == 0 and restored.stdout.strip() == "1 restored, 0 unchanged, 0 skipped"
    unknown = runner.invoke(app, ["restore", "nope.png", "--index-dir", str(index_dir)])
    assert unknown.exit_code == 1 and unknown.output.strip() == "error: not removed from the index: nope.png"
    patterns = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--include-removed", "--exclude", "flower_*", "--exclude", "*.tif", "-q"])
    assert patterns.exit_code == 0, patterns.output
    assert patterns.stdout.startswith("1 indexed, 4 unchanged, 0 skipped, 0 gone from disk, 4 excluded in ")
    assert runner.invoke(app, ["list", "--removed", "--json", "--index-dir", str(index_dir)]).stdout == ""
    bad = runner.invoke(app, ["index", str(db), "--index-dir", str(index_dir), "--exclude", "/"])
    assert bad.exit_code == 1 and bad.output.strip() == "error: exclusion pattern '/' matches no name; give a glob such as '*.tif' or 'thumbs'"


def test_weights_option_loads_that_checkpoint(dalf_indexed, weights_path, tmp_path, monkeypatch):
    db, index_dir = dalf_indexed
    monkeypatch.delenv("DALF_WEIGHTS")  # and the private cache is empty: only --weights can find them
    query = db / "flower_1" / "view0.png"
    missing = runner.invoke(app, ["query", str(query), "--weights", str(tmp_path / "no.pth"), "--index-dir", str(index_dir)])
    assert missing.exit_code == 1 and missing.output.strip() == f"error: {tmp_path / 'no.pth'}: weights file not found"
    found = runner.invoke(app, ["query", str(query), "-k", "1", "--weights", str(weights_path), "--index-dir", str(index_dir)])
    assert found.exit_code == 0, found.output
    assert found.stdout.split()[-2:] == ["flower_1/view0.png", "[flower_1]"]
    for command in (["match", str(query), str(query)], ["restore", "x.png"], ["check", "--repair"], ["index", str(db)],
                    ["benchmark", str(db)], ["demo"], ["bench-retrieval"], ["extract", str(query)]):
        assert "--weights" in runner.invoke(app, [*command, "--help"]).stdout, command
    matched = runner.invoke(app, ["match", str(query), str(query), "--weights", str(tmp_path / "no.pth")])
    assert matched.exit_code == 1 and "no.pth: weights file not found" in matched.output


def test_info_before_the_first_build_says_none_yet(tmp_path):
    RetrievalEngine.create(tmp_path / "index", IndexConfig(method="orb")).close()
    result = runner.invoke(app, ["info", "--index-dir", str(tmp_path / "index")])
    assert result.exit_code == 0
    assert [line.split() for line in result.stdout.splitlines() if line.startswith("vocabulary ")] == [["vocabulary", "none", "yet"]]
    assert "None" not in result.stdout
