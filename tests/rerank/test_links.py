"""Verified links between indexed views, made at index time, and queries that follow them."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.rerank import Evidence, Scored
from dalf_retrieval.rerank.links import LINK_ANCHORS, anchors, through_scores
from dalf_retrieval.samples import make_sample_collection
from dalf_retrieval.index.store import Store

CONFIG = IndexConfig(vocab_size=40, sample=2000)


def _scored(image_id: int, verified: int) -> Scored:
    """A re-ranked hit with ``verified`` matches, all interior, of twice as many mutual ones."""
    return Scored(image_id, float(verified), Evidence(np.zeros((verified, 2), np.int64), 2 * verified, verified))


def test_through_scores_take_the_weaker_of_the_two_counts_and_the_best_anchor():
    first, second = _scored(1, 80), _scored(2, 30)
    assert first.evidence.confident and second.evidence.confident
    links = {1: [(7, 200), (8, 10)], 2: [(7, 50), (9, 40)]}
    assert through_scores([first, second], links) == {7: 40.0, 8: 5.0, 9: 15.0}


def test_only_confident_first_hits_are_anchors():
    weak = _scored(3, 8)  # too few matches to be confident, however unlikely by chance
    assert not weak.evidence.confident
    head = [weak, _scored(1, 80)] + [_scored(10 + i, 50) for i in range(LINK_ANCHORS)]
    assert [s.id for s in anchors(head)] == [1, 10, 11, 12]  # the confident ones among the first LINK_ANCHORS


def test_store_keeps_links_both_ways_and_forgets_them_with_an_image(tmp_path):
    store = Store(tmp_path / "index.sqlite")
    rows = [{"path": f"{n}.png", "root": "/r", "sha256": str(n), "width": 1, "height": 1} for n in range(4)]
    a, b, c, d = store.add_images(rows)
    assert store.unlinked_ids() == [a, b, c, d]
    store.add_links({a: [(b, 40), (c, 12), (99, 50)], b: []})  # 99: removed meanwhile, dropped
    assert store.unlinked_ids() == [c, d]
    assert store.links_of([a, b, c]) == {a: [(b, 40), (c, 12)], b: [(a, 40)], c: [(a, 12)]}
    assert store.link_count() == 2
    store.remove_images([a])
    assert store.links_of([a, b, c]) == {} and store.link_count() == 0


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("db")
    make_sample_collection(root)
    return root


@pytest.fixture(scope="module")
def built(collection, extractor, tmp_path_factory) -> Path:
    """The collection indexed with links, once for the module."""
    directory = tmp_path_factory.mktemp("linked") / "idx"
    with RetrievalEngine.create(directory, CONFIG, extractor) as engine:
        engine.index_folder(collection)
    return directory


@pytest.fixture
def linked(built, extractor, tmp_path):
    """A copy of the linked index, this test's own to change."""
    shutil.copytree(built, tmp_path / "idx")
    with RetrievalEngine.open(tmp_path / "idx", extractor, read_only=False) as engine:
        yield engine


def test_indexing_links_views_of_one_object_and_nothing_else(linked):
    rows = {r["id"]: r for r in linked.parts().store.images()}
    links = linked.parts().store.links_of(rows)
    assert linked.parts().store.unlinked_ids() == []
    pairs = {(i, other) for i, found in links.items() for other, _ in found}
    assert pairs and all((other, i) in pairs for i, other in pairs)  # both ways
    assert all(rows[i]["label"] == rows[other]["label"] for i, other in pairs)
    assert len({rows[i]["label"] for i, _ in pairs}) >= len({r["label"] for r in rows.values()}) // 2


def test_a_query_reaches_the_views_linked_to_its_confident_hit(linked, collection, extractor, tmp_path):
    """With one candidate re-ranked, the linked views of that confident hit still join the
    results, matched with the query; an index without links leaves them unverified."""
    query = collection / "china_0" / "view1.png"
    hits = linked.query(query, k=3, rerank=1)
    assert hits[0].confident and hits[0].path == "china_0/view1.png"
    assert [h.label for h in hits] == ["china_0"] * 3 and all(h.verified is not None for h in hits)
    with RetrievalEngine.create(tmp_path / "plain", IndexConfig(vocab_size=40, sample=2000, links=0), extractor) as plain:
        plain.index_folder(collection)
        assert plain.parts().store.link_count() == 0
        assert [h.verified is None for h in plain.query(query, k=3, rerank=1)] == [False, True, True]


def test_a_new_image_is_linked_to_the_views_indexed_before(linked, collection, tmp_path):
    import cv2

    before = linked.parts().store.link_count()
    extra = tmp_path / "more"
    extra.mkdir()
    image = cv2.imread(str(collection / "flower_1" / "view2.png"))
    cv2.imwrite(str(extra / "brighter.png"), cv2.convertScaleAbs(image, alpha=1.1, beta=8))
    linked.add([extra / "brighter.png"])
    new_id = max(r["id"] for r in linked.parts().store.images())
    found = linked.parts().store.links_of([new_id])[new_id]
    labels = {r["id"]: r["label"] for r in linked.parts().store.images()}
    assert found and {labels[other] for other, _ in found} == {"flower_1"}
    assert linked.parts().store.link_count() == before + len(found)
    assert all((new_id, verified) in linked.parts().store.links_of([other])[other] for other, verified in found)
