"""``groups``: the objects of a collection from the links between its views (a lone view joins
on one link, groups merge on several), following the index as images are added and removed;
their agreement with labels; contact sheets."""

from __future__ import annotations

import json

import cv2
import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.grouping import agreement, groups, unlabelled_objects
from dalf_retrieval.samples import make_sample_collection

runner = CliRunner()


def test_lone_views_join_on_one_link_and_groups_merge_only_on_several():
    links = [(1, 2, 30), (2, 3, 12), (5, 6, 9), (7, 99, 40)]  # 99 is not an image any more: its link is ignored
    assert groups(range(1, 9), links) == [[1, 2, 3], [5, 6]]
    assert groups(range(1, 9), links, min_size=3) == [[1, 2, 3]]
    assert groups([], links) == []
    bag, box = [(1, 2, 50), (2, 3, 40), (1, 3, 45)], [(4, 5, 50), (5, 6, 40), (4, 6, 45)]
    chance = [(3, 4, 11)]  # one verified chance match between two objects
    assert groups(range(1, 7), bag + box + chance) == [[1, 2, 3], [4, 5, 6]]
    assert groups(range(1, 7), bag + box + chance, join=1) == [[1, 2, 3, 4, 5, 6]]  # connected components chain
    across = [(1, 4, 20), (2, 5, 18), (3, 6, 15), (1, 5, 12)]  # one object's views in two groups, linked 4 times
    assert groups(range(1, 7), bag + box + across) == [[1, 2, 3, 4, 5, 6]]
    assert groups(range(1, 7), bag + box + across[:3]) == [[1, 2, 3], [4, 5, 6]]  # 3 < JOIN_LINKS
    late = [(7, 8, 30), (8, 1, 5), (7, 2, 5), (8, 3, 4), (7, 1, 3)]  # {7, 8} forms after its links to the bag were first seen
    assert groups(range(1, 9), bag + late) == [[1, 2, 3, 7, 8]]  # the next pass counts them again


def test_agreement_counts_pairs():
    labels = {1: "a", 2: "a", 3: "b", 4: "b", 5: "b", 6: "c"}
    found = [[1, 2, 3], [4, 5]]  # one wrong pair in three, b split
    figures = agreement(found, labels)
    assert figures["precision"] == pytest.approx(2 / 4) and figures["recall"] == pytest.approx(2 / 4)
    assert (figures["groups"], figures["objects"]) == (2, 2)
    assert agreement([], labels)["recall"] == 0.0 and agreement([], labels)["precision"] == 1.0


def test_an_image_without_a_folder_takes_its_groups_object():
    paths = {1: "bag/a.png", 2: "IMG_2.jpg", 3: "bag/b.png", 4: "IMG_4.jpg", 5: "IMG_5.jpg", 6: "IMG_6.jpg", 7: "cup/c.png"}
    links = [(1, 4, 50), (4, 3, 40), (3, 7, 30), (5, 6, 25)]  # {1, 3, 4, 7}: bag twice, cup once; {5, 6}: no label
    assert unlabelled_objects(paths, links) == {4: "bag", 5: "IMG_5.jpg", 6: "IMG_5.jpg"}  # 2, linked to nothing, stays its own
    assert unlabelled_objects(paths, [(1, 3, 40)]) == {}


def listed(directory, *options: str) -> dict:
    result = runner.invoke(app, ["groups", "--index-dir", str(directory), "--json", *options])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_groups_follow_the_index_without_a_rebuild(tmp_path):
    """Four objects of three views: four groups, one per label; a new view joins its object's
    group with the update that indexes it, a removed one leaves it, and contact sheets show each."""
    root = tmp_path / "photos"
    make_sample_collection(root, objects_per_photo=2, views=3)
    extra = tmp_path / "later"
    make_sample_collection(extra, objects_per_photo=1, views=4)  # china_0 and flower_0 again, a 4th view each
    directory = tmp_path / "idx"
    with RetrievalEngine.create(directory, IndexConfig(method="sift", vocab_size=20, sample=2000)) as engine:
        engine.index_folder(root)
    found = listed(directory)
    assert found["images"] == 12 and found["alone"] == 0
    assert sorted(tuple(g["labels"]) for g in found["groups"]) == [("china_0",), ("china_1",), ("flower_0",), ("flower_1",)]
    assert all(len(g["paths"]) == 3 and len(g["ids"]) == 3 for g in found["groups"])

    (root / "china_0" / "view3.png").write_bytes((extra / "china_0" / "view3.png").read_bytes())
    with RetrievalEngine.open(directory, read_only=False) as engine:
        engine.index_folder(root)  # the update links the new view
        engine.remove([root / "flower_1" / "view0.png"])
    after = {tuple(g["labels"]): g for g in listed(directory)["groups"]}
    assert "china_0/view3.png" in after[("china_0",)]["paths"] and len(after[("china_0",)]["paths"]) == 4
    assert "flower_1/view0.png" not in after[("flower_1",)]["paths"] and len(after[("flower_1",)]["paths"]) == 2

    text = runner.invoke(app, ["groups", "--index-dir", str(directory), "--sheets", str(tmp_path / "sheets")])
    assert text.exit_code == 0 and text.stdout.startswith("4 groups of 2 views or more among 12 images (0 alone)")
    sheets = sorted((tmp_path / "sheets").glob("group_*.jpg"))
    assert len(sheets) == 4 and cv2.imread(str(sheets[0])).shape[0] > 160
    assert listed(directory, "--min-size", "4")["groups"][0]["labels"] == {"china_0": 4}
