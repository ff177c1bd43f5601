"""dalf-retrieve check [--repair]: every kind of damage is found, and repair rebuilds what is derived."""

from __future__ import annotations

import json
import sqlite3
import struct
import zipfile

import cv2
import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.index.directory import FEATURES_DB
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.samples import make_sample_collection


runner = CliRunner()


@pytest.fixture
def built(tmp_path):
    root = tmp_path / "db"
    make_sample_collection(root, objects_per_photo=2, views=2)
    directory = tmp_path / "idx"
    engine = RetrievalEngine.create(directory, IndexConfig(method="sift", vocab_size=10, sample=1000))
    engine.index_folder(root)
    engine.close()
    return root, directory


def status(directory, *extra):
    result = runner.invoke(app, ["check", "--index-dir", str(directory), "--json", *extra])
    assert "Traceback" not in result.output
    return result.exit_code, {f["check"]: f for f in json.loads(result.stdout)}


def change_features(directory, sql, *args):
    """Damage ``features.sqlite`` behind the index's back."""
    db = sqlite3.connect(directory / FEATURES_DB)
    db.execute(sql, args)
    db.commit()
    db.close()


def test_a_healthy_index_passes(built):
    _, directory = built
    code, findings = status(directory)
    assert code == 0 and all(f["ok"] for f in findings.values())
    assert list(findings) == ["database", "features", "vocabulary", "histograms", "vectors", "links", "orphans"]
    text = runner.invoke(app, ["check", "--index-dir", str(directory)])
    assert text.exit_code == 0 and text.stdout.splitlines()[0].split() == ["database", "ok", "index.sqlite", "and", "features.sqlite", "intact"]


def test_links_cut_short_are_found_and_made(built):
    _, directory = built
    db = sqlite3.connect(directory / "index.sqlite")
    made = db.execute("select count(*) from links").fetchone()[0]
    db.execute("delete from links")
    db.execute("update images set linked = null where id in (select id from images order by id limit 3)")
    db.commit()
    db.close()
    code, findings = status(directory)
    assert code == 1 and findings["links"]["detail"] == "3 of 8 images not linked yet (an update was cut short)"
    code, findings = status(directory, "--repair")
    assert code == 0 and findings["links"]["repaired"] == ["linked 3 images to their views"]
    code, findings = status(directory)
    assert code == 0 and findings["links"]["ok"] and made > 0


def test_damage_is_found_and_repaired(built):
    root, directory = built
    engine = RetrievalEngine.open(directory)
    rows = {r["path"]: r for r in engine.parts().store.images()}
    engine.close()
    lost, garbled, changed = rows["flower_0/view0.png"], rows["flower_0/view1.png"], rows["china_0/view0.png"]
    change_features(directory, "delete from features where sha256 in (?, ?)", lost["sha256"], changed["sha256"])
    change_features(directory, "update features set data = x'00' where sha256 = ?", garbled["sha256"])
    change_features(directory, "insert into features (sha256, data) values (?, x'00')", "f" * 64)  # no row uses it
    image = cv2.imread(str(root / "china_0" / "view0.png"))
    cv2.imwrite(str(root / "china_0" / "view0.png"), cv2.flip(image, 0))  # its file changed since
    for checkpoint in directory.glob("vectors-*.faiss"):
        checkpoint.unlink()
    (directory / "vocabulary-0000dead.npy").write_bytes(b"x")  # a vocabulary the index no longer uses
    db = sqlite3.connect(directory / "index.sqlite")
    db.execute("update images set words = null where path = 'china_1/view1.png'")
    db.commit()
    db.close()

    code, findings = status(directory)
    assert code == 1 and findings["database"]["ok"]
    assert not findings["features"]["ok"] and "3 of 8 images" in findings["features"]["detail"]
    assert "missing" in findings["features"]["detail"] and "unreadable" in findings["features"]["detail"]
    assert not findings["histograms"]["ok"] and "7 of 8 current" in findings["histograms"]["detail"]
    assert not findings["vectors"]["ok"] and "missing" in findings["vectors"]["detail"]
    assert not findings["orphans"]["ok"] and "1 feature rows, 1 files" in findings["orphans"]["detail"]
    assert f"{FEATURES_DB} row {'f' * 64}" in findings["orphans"]["detail"] and "vocabulary-0000dead.npy" in findings["orphans"]["detail"]

    code, findings = status(directory, "--repair")
    assert code == 0
    actions = findings["features"]["repaired"]
    assert "re-extracted flower_0/view0.png" in actions and "re-extracted flower_0/view1.png" in actions
    assert any(a.startswith("removed china_0/view0.png: its features were lost") for a in actions)
    assert findings["histograms"]["repaired"] and findings["vectors"]["repaired"] and findings["orphans"]["repaired"]
    code, findings = status(directory)
    assert code == 0 and all(f["ok"] for f in findings.values())
    engine = RetrievalEngine.open(directory)
    assert len(engine.parts().store.images()) == 7
    assert engine.query(root / "flower_0" / "view0.png", k=1)[0].path == "flower_0/view0.png"
    engine.close()


def test_a_vocabulary_deleted_behind_the_index_is_retrained(built):
    root, directory = built
    for vocabulary in directory.glob("vocabulary-*.npy"):
        vocabulary.unlink()
    code, findings = status(directory)
    assert code == 1 and "is missing" in findings["vocabulary"]["detail"]
    query = runner.invoke(app, ["query", str(root / "flower_0" / "view0.png"), "--index-dir", str(directory)])
    assert query.exit_code == 1 and "is missing; repairing the index retrains it (dalf-retrieve check --repair)" in query.output
    code, findings = status(directory, "--repair")
    assert code == 0 and findings["vocabulary"]["repaired"][0].startswith("retrained from the stored features")
    engine = RetrievalEngine.open(directory)
    assert all(f.ok for f in engine.check())
    engine.close()


def test_a_damaged_vocabulary_does_not_hide_a_missing_vector_checkpoint(built):
    _, directory = built
    for vocabulary in directory.glob("vocabulary-*.npy"):
        vocabulary.write_bytes(b"garbage")
    for checkpoint in directory.glob("vectors-*.faiss"):
        checkpoint.unlink()
    code, findings = status(directory)
    assert code == 1 and "is unreadable" in findings["vocabulary"]["detail"]
    assert not findings["histograms"]["ok"] and "not checked: the vocabulary is unusable" in findings["histograms"]["detail"]
    assert not findings["vectors"]["ok"] and "is missing (vectors-" in findings["vectors"]["detail"]
    code, findings = status(directory, "--repair")
    assert code == 0 and findings["vectors"]["repaired"] == ["rebuilt from the histograms"]


def test_a_deleted_feature_file_and_stale_vectors_are_both_named(built):
    _, directory = built
    engine = RetrievalEngine.open(directory)
    row = engine.parts().store.images()[0]
    engine.close()
    change_features(directory, "delete from features where sha256 = ?", row["sha256"])
    db = sqlite3.connect(directory / "index.sqlite")
    db.execute("delete from index_info where key = 'vectors_checkpoint'")  # an update cut short
    db.commit()
    db.close()
    code, findings = status(directory)
    assert code == 1 and f"{row['path']} (missing)" in findings["features"]["detail"]
    assert "no vector checkpoint" in findings["vectors"]["detail"]
    assert status(directory, "--repair")[0] == 0 and status(directory)[0] == 0


def test_a_damaged_features_database_is_reported_not_rewritten(built):
    root, directory = built
    with open(directory / FEATURES_DB, "r+b") as db:
        db.write(b"\0" * 16)  # the SQLite header
    before = (directory / FEATURES_DB).read_bytes()
    for extra in ((), ("--repair",)):
        code, findings = status(directory, *extra)
        assert code == 1 and list(findings) == ["database"]
        assert f"{FEATURES_DB}: " in findings["database"]["detail"] and "damaged or not a features database" in findings["database"]["detail"]
    update = runner.invoke(app, ["index", str(root), "--index-dir", str(directory), "-q"])  # not "0 indexed, 8 unchanged"
    assert update.exit_code == 1 and "damaged or not a features database" in update.output
    assert (directory / FEATURES_DB).read_bytes() == before


@pytest.mark.parametrize("damage", ["truncated", "bit-flipped"])
def test_a_damaged_vector_state_file_is_searched_around_and_repaired(built, damage):
    root, directory = built
    (state,) = directory.glob("vectors-*.npz")
    content = bytearray(state.read_bytes())
    if damage == "truncated":
        state.write_bytes(content[: len(content) // 2])
    else:  # the last byte of the first array's data (a zip member's local header: 30 bytes, its name, its extra field)
        first = zipfile.ZipFile(state).infolist()[0]
        name_length, extra_length = struct.unpack("<HH", content[first.header_offset + 26: first.header_offset + 30])
        content[first.header_offset + 30 + name_length + extra_length + first.compress_size - 1] ^= 0xFF
        state.write_bytes(bytes(content))
    query = next(root.rglob("*.png"))
    answered = runner.invoke(app, ["query", str(query), "--index-dir", str(directory), "-k", "1", "--json"])
    assert answered.exit_code == 0 and json.loads(answered.stdout)["hits"][0]["path"] == query.relative_to(root).as_posix()
    code, findings = status(directory)
    assert code == 1 and "is unreadable" in findings["vectors"]["detail"] and "Traceback" not in findings["vectors"]["detail"]
    assert runner.invoke(app, ["check", "--index-dir", str(directory), "--repair"]).exit_code == 0
    code, findings = status(directory)
    assert code == 0 and all(f["ok"] for f in findings.values())
    assert runner.invoke(app, ["index", str(root), "--index-dir", str(directory), "-q"]).exit_code == 0


def test_a_deleted_features_database_is_refused_then_re_extracted_by_repair(built):
    root, directory = built
    query = next(root.rglob("*.png"))
    (directory / FEATURES_DB).unlink()
    for command in (["query", str(query), "-k", "1"], ["index", str(root), "-q"]):
        refused = runner.invoke(app, [*command, "--index-dir", str(directory)])
        assert refused.exit_code == 1 and len(refused.output.strip().splitlines()) == 1, refused.output
        assert f"{FEATURES_DB}: missing" in refused.output and "check --repair" in refused.output
    assert not (directory / FEATURES_DB).exists()  # the refused update made no empty one
    code, findings = status(directory)
    assert code == 1 and f"{FEATURES_DB} is missing" in findings["features"]["detail"]
    repaired = runner.invoke(app, ["check", "--index-dir", str(directory), "--repair"])
    assert repaired.exit_code == 0 and "re-extracted" in repaired.output
    code, findings = status(directory)
    assert code == 0 and all(f["ok"] for f in findings.values())
    answered = runner.invoke(app, ["query", str(query), "--index-dir", str(directory), "-k", "1", "--json"])
    hit = json.loads(answered.stdout)["hits"][0]
    assert hit["path"] == query.relative_to(root).as_posix() and hit["verified"] > 20


def test_check_while_an_update_runs_says_so_rather_than_calling_it_cut_short(built):
    root, directory = built
    writer = RetrievalEngine.open(directory, read_only=False)  # holds the writer lock, as a running index does
    try:
        result = runner.invoke(app, ["check", "--index-dir", str(directory)])
        assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
        assert "an update is running in another process" in result.output and "PROBLEM" not in result.output
    finally:
        writer.close()
    assert runner.invoke(app, ["check", "--index-dir", str(directory)]).exit_code == 0
