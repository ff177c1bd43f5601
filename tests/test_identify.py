"""``identify``: a photo's objects ranked by the evidence of their views together, confident
only through a confident view; the command line's text and JSON."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.identify import OBJECT_VIEWS, objects
from dalf_retrieval.results import Hit
from dalf_retrieval.samples import make_sample_collection

runner = CliRunner()


def hit(rank: int, label: str, significance: float | None, confident: bool | None = False, score: float = 0.5) -> Hit:
    verified = None if significance is None else int(significance)
    return Hit(rank, f"{label}/view{rank}.png", label, score, rank, verified, significance=significance, confident=confident)


def test_an_object_that_several_views_confirm_outranks_one_image_that_verified_by_chance():
    found = objects([hit(1, "clutter", 9.0), hit(2, "bag", 6.0), hit(3, "bag", 5.5), hit(4, "clutter", 0.3), hit(5, "bag", 4.0)])
    assert [o.label for o in found] == ["bag", "clutter"]
    assert found[0].score == pytest.approx(15.5) and [v.rank for v in found[0].views] == [2, 3, 5]
    assert found[1].score == pytest.approx(9.3) and all(o.confident is False for o in found)


def test_an_object_is_confident_only_through_the_leading_confident_hits_and_counts_its_best_views_only():
    many = [hit(n, "bag", 3.0) for n in range(1, 8)] + [hit(8, "box", 20.0, confident=True)]
    box, bag = objects(many)
    assert bag.label == "bag" and bag.score == pytest.approx(3.0 * OBJECT_VIEWS) and len(bag.views) == 7 and bag.confident is False
    assert box.score == pytest.approx(20.0) and box.confident is False  # a confident view below a weak first hit: by chance, maybe
    both = objects([hit(1, "bag", 40.0, True), hit(2, "box", 25.0, True), hit(3, "cup", 30.0, False), hit(4, "pen", 12.0, True)])
    assert [(o.label, o.confident) for o in both] == [("bag", True), ("cup", False), ("box", True), ("pen", False)]
    plain = objects([hit(1, "a", None, None, 0.9), hit(2, "b", None, None, 0.8), hit(3, "b", None, None, 0.7)])
    assert [o.label for o in plain] == ["b", "a"] and plain[0].confident is None  # not re-ranked: first-stage scores, no verdict
    tie = objects([hit(1, "a", 5.0), hit(2, "b", 5.0)])
    assert [o.label for o in tie] == ["a", "b"]  # equal evidence: the better first view first
    assert objects([]) == []


@pytest.fixture(scope="module")
def indexed(tmp_path_factory):
    root = tmp_path_factory.mktemp("identify")
    make_sample_collection(root / "photos", objects_per_photo=2, views=3)
    with RetrievalEngine.create(root / "idx", IndexConfig(method="sift", vocab_size=20, sample=2000)) as engine:
        engine.index_folder(root / "photos")
    return root / "photos", root / "idx"


def test_identify_names_the_object_of_each_photo(indexed):
    photos, directory = indexed
    queries = [photos / "flower_1" / "view2.png", photos / "china_0" / "view1.png"]
    result = runner.invoke(app, ["identify", *map(str, queries), "--index-dir", str(directory), "-k", "2", "--json", "-q"])
    assert result.exit_code == 0, result.output
    answers = [json.loads(line) for line in result.stdout.splitlines()]
    assert [a["objects"][0]["label"] for a in answers] == ["flower_1", "china_0"]
    for answer in answers:
        first = answer["objects"][0]
        assert answer["confident"] and first["confident"] and len(answer["objects"]) == 2
        assert {v["label"] for v in first["views"]} == {first["label"]} and len(first["views"]) == 3
        assert first["score"] > answer["objects"][1]["score"]
    text = runner.invoke(app, ["identify", str(queries[0]), "--index-dir", str(directory), "-k", "1"])
    assert text.exit_code == 0 and text.stdout.splitlines()[1].split()[-2:] == ["flower_1", "(flower_1/view2.png)"]
    only = runner.invoke(app, ["identify", str(queries[0]), "--index-dir", str(directory), "--label", "china_1", "--json"])
    assert {o["label"] for o in json.loads(only.stdout)["objects"]} == {"china_1"}
    missing = runner.invoke(app, ["identify", str(photos / "nothing.png"), "--index-dir", str(directory)])
    assert missing.exit_code == 1 and "no such file" in missing.output


def test_a_collection_without_folders_is_identified_by_its_groups(tmp_path):
    """Views indexed loose at the collection's top: identify answers with the group of linked
    views (named by its first view), not with one object per file."""
    make_sample_collection(tmp_path / "sorted", objects_per_photo=2, views=3)
    loose = tmp_path / "loose"
    loose.mkdir()
    for view in sorted((tmp_path / "sorted").glob("*/view*.png")):
        (loose / f"{view.parent.name}-{view.name}").write_bytes(view.read_bytes())
    with RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift", vocab_size=20, sample=2000)) as engine:
        engine.index_folder(loose)
    result = runner.invoke(app, ["identify", str(loose / "flower_1-view2.png"), "--index-dir", str(tmp_path / "idx"), "--json"])
    assert result.exit_code == 0, result.output
    first = json.loads(result.stdout)["objects"][0]
    assert first["confident"] and {v["path"] for v in first["views"]} == {f"flower_1-view{n}.png" for n in range(3)}
    assert first["label"] == "flower_1-view0.png"  # the group's first view (files are indexed in name order)
