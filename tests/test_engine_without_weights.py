"""The engine's life cycle on a fake feature method: no weights, no network, a few seconds.
test_engine.py runs the engine's paths on SIFT, and once end to end through DALF."""

from __future__ import annotations

import cv2
import pytest

from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import IncompatibleIndexError, RetrievalError
from dalf_retrieval.samples import make_sample_collection
from fake_method import FakeMethod

CONFIG = IndexConfig(method="fake", vocab_size=20, sample=2000, links=0)


@pytest.fixture
def indexed(tmp_path, monkeypatch):
    monkeypatch.setenv("DALF_WEIGHTS", str(tmp_path / "no-weights-here.pth"))  # anything that loaded DALF would fail
    root = tmp_path / "db"
    make_sample_collection(root, objects_per_photo=2, views=2)
    engine = RetrievalEngine.create(tmp_path / "idx", CONFIG, FakeMethod())
    report = engine.index_folder(root)
    yield engine, root, report
    engine.close()


def test_index_query_update_remove_and_restore(indexed):
    engine, root, report = indexed
    assert len(report.added) == 8 and not report.skipped and engine.summary()["method"] == "fake"
    query = root / "china_0" / "view1.png"
    hits = engine.query(query, k=3)
    assert hits[0].path == "china_0/view1.png" and hits[0].verified > hits[1].verified
    assert engine.index_folder(root).unchanged == sorted(report.added)  # nothing read again
    cv2.imwrite(str(query), cv2.flip(cv2.imread(str(query)), 1))  # a changed file is indexed again
    assert engine.index_folder(root).added == ["china_0/view1.png"]
    assert engine.remove([query]) == ["china_0/view1.png"]
    assert engine.index_folder(root).excluded == ["china_0/view1.png"]  # a removal sticks
    assert engine.restore([query]).added == ["china_0/view1.png"]
    assert engine.query(query, k=1)[0].path == "china_0/view1.png"
    assert all(f.ok for f in engine.check())


def test_a_reader_needs_the_method_the_index_was_built_with(indexed):
    engine, root, _ = indexed
    engine.close()
    with RetrievalEngine.open(engine.directory) as reader, pytest.raises(IncompatibleIndexError, match="feature method 'fake', which"):
        reader.query(root / "china_0" / "view0.png")
    with RetrievalEngine.open(engine.directory, feature_method=FakeMethod()) as reader:
        assert reader.query(root / "china_0" / "view0.png", k=1)[0].path == "china_0/view0.png"


def test_an_unknown_method_name_without_the_method_is_refused(tmp_path):
    with pytest.raises(RetrievalError, match="unknown method 'fake'"):
        RetrievalEngine.create(tmp_path / "idx", CONFIG)


def test_each_stage_after_the_images_reports_its_name(tmp_path):
    """The bar never sits at N/N with its clock stopped: the vocabulary, the words, the
    vectors and the links each report their name (``Stage``), and the images their keys."""
    from dalf_retrieval.results import Stage

    root = tmp_path / "db"
    make_sample_collection(root, objects_per_photo=2, views=2)
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="fake", vocab_size=20, sample=2000), FakeMethod())
    reports = []
    engine.index_folder(root, progress=lambda done, total, what: reports.append((done, total, what)))
    images = [r for r in reports if not isinstance(r[2], Stage)]
    assert [done for done, _, _ in images] == list(range(1, 9)) and reports[: len(images)] == images
    stages = [what for _, _, what in reports[len(images):]]
    assert all(isinstance(what, Stage) for what in stages)
    assert list(dict.fromkeys(stages)) == ["training the vocabulary", "counting each image's words", "building the vectors",
                                           "linking the views of each object"]
    assert ("counting each image's words" in stages) and reports[-1][:2] == (8, 8)  # the links of all 8 counted
    (root / "flower_0" / "view0.png").unlink()
    cv2.imwrite(str(root / "new.png"), cv2.imread(str(root / "flower_1" / "view0.png"))[::-1])
    reports.clear()
    engine.index_folder(root, progress=lambda done, total, what: reports.append((done, total, what)))
    assert "updating the vectors" in [what for _, _, what in reports if isinstance(what, Stage)]
    engine.close()


def test_a_collection_moved_to_another_folder_keeps_its_features(tmp_path, monkeypatch):
    """Photos moved (or their folder renamed): indexing the new place re-keys their rows,
    keeping ids, features and words, and extracts nothing; the old place is not "duplicates"."""
    import shutil

    from typer.testing import CliRunner

    from dalf_retrieval.cli import app

    root = tmp_path / "photos"
    make_sample_collection(root, objects_per_photo=2, views=2)
    engine = RetrievalEngine.create(tmp_path / "idx", CONFIG, FakeMethod())
    engine.index_folder(root)
    before = {r["sha256"]: r["id"] for r in engine.parts().store.images()}
    engine.close()
    shutil.move(root, tmp_path / "moved")
    (tmp_path / "moved" / "flower_0").rename(tmp_path / "moved" / "flower_zero")  # a folder renamed too: its label follows
    engine = RetrievalEngine.open(tmp_path / "idx", FakeMethod(), read_only=False)
    extracted, extract = [], FakeMethod.extract
    monkeypatch.setattr(FakeMethod, "extract", lambda self, *args: extracted.append(args) or extract(self, *args))
    report = engine.index_folder(tmp_path / "moved")
    assert len(report.moved) == 8 and not report.added and not report.skipped and extracted == []
    rows = engine.parts().store.images()
    assert {r["sha256"]: r["id"] for r in rows} == before and {r["root"] for r in rows} == {str(tmp_path / "moved")}
    assert {r["label"] for r in rows} == {"flower_zero", "flower_1", "china_0", "china_1"}
    hits = engine.query(tmp_path / "moved" / "china_1" / "view0.png", k=1)
    engine.close()
    summary = CliRunner().invoke(app, ["index", str(tmp_path / "moved"), "--index-dir", str(tmp_path / "idx"), "-q"])
    assert "0 indexed, 8 unchanged, 0 skipped" in summary.output  # the next run: nothing to do
    assert hits[0].path == "china_1/view0.png"
