"""Filtered queries (``--label``, ``--under``, ``--since``): no stage returns an image the filter
leaves out (random filters over random queries), the first stage finds the best of those it
keeps (exact and compressed), and bad filters are one-line errors."""

from __future__ import annotations

import time

import numpy as np
import pytest
from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.config import QueryConfig
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import RetrievalError
from dalf_retrieval.index import vector_index
from dalf_retrieval.index.filters import admitted, normalised_since, normalised_under
from dalf_retrieval.index.vector_index import VectorIndex
from dalf_retrieval.samples import make_sample_collection

runner = CliRunner()


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    """36 views of 12 objects (labels), in two folders of keys, indexed at two times a second
    apart; links between views on, so the links stage can bring in views too."""
    root = tmp_path_factory.mktemp("filtered")
    make_sample_collection(root / "first", objects_per_photo=2, views=3)
    make_sample_collection(root / "second", objects_per_photo=4, views=3, size=(240, 180))  # other pixels than first's
    paths = sorted(root.rglob("*.png"))
    first, second = [p for p in paths if p.parts[-3] == "first"], [p for p in paths if p.parts[-3] == "second"]
    directory = root / "idx"
    with RetrievalEngine.create(directory, IndexConfig(method="sift", vocab_size=20, sample=2000)) as engine:
        engine.add(first, root=root)
        time.sleep(1.1)  # indexed_at is kept to the second
        middle = normalised_since(time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()))
        time.sleep(1.1)
        engine.add(second, root=root)
        rows = list(engine.images())
    return root, directory, paths, middle, rows


def keeps(row, config: QueryConfig) -> bool:
    """Whether ``config``'s filter keeps the image of ``row``, as the documentation defines it."""
    return ((not config.labels or row.label in config.labels)
            and (not config.under or row.path.startswith(config.under + "/"))
            and (not config.since or row.indexed_at >= config.since))


def test_no_query_returns_an_image_its_filter_leaves_out(collection):
    """80 random filters (labels, folders, times, and their combinations) over random queries,
    with re-ranking, expansion, links and the second pass on: every hit is kept by the filter,
    and with nothing but the first stage the hits are the best kept images of the unfiltered
    ranking, in its order; asked for more hits than it keeps, a query gets all it keeps."""
    root, directory, paths, middle, rows = collection
    labels = sorted({r.label for r in rows})
    folders = ["first", "second", "second/china_1", "first/flower_0", "secon", "nothing"]  # labels are key folders here
    rng = np.random.default_rng(0)
    with RetrievalEngine.open(directory) as engine:
        for trial in range(80):
            config = QueryConfig(
                k=int(rng.integers(1, 25)), rerank=int(rng.choice([0, 5, 100])), expand=bool(rng.random() < 0.3),
                labels=tuple(rng.choice(labels, int(rng.integers(0, 3)), replace=False)) if rng.random() < 0.6 else (),
                under=str(rng.choice(folders)) if rng.random() < 0.5 else "",
                since=middle if rng.random() < 0.3 else "",
            )
            config = QueryConfig(**{**vars(config), "expand": config.expand and config.rerank > 0}).validate()
            query = paths[int(rng.integers(len(paths)))]
            hits = engine.query(query, config)
            kept = {r.id for r in rows if keeps(r, config)}
            assert {h.id for h in hits} <= kept, (trial, config)
            if config.rerank == 0:
                everything = engine.query(query, k=len(rows), rerank=0)
                assert [h.id for h in hits] == [h.id for h in everything if h.id in kept][: config.k], (trial, config)
            elif config.k >= len(kept):  # every kept image is ranked, however weak
                assert {h.id for h in hits} == kept, (trial, config)


def test_each_kind_of_filter_on_the_command_line(collection):
    root, directory, paths, middle, rows = collection
    query = str(root / "second" / "china_1" / "view0.png")

    def listed(*options: str) -> list[str]:
        result = runner.invoke(app, ["query", query, "--index-dir", str(directory), "-k", "30", "--json", *options])
        assert result.exit_code == 0, result.output
        import json

        return [h["path"] for h in json.loads(result.stdout)["hits"]]

    assert {p.rsplit("/", 1)[0] for p in listed("--label", "first/china_0", "--label", "second/flower_1")} == {"first/china_0", "second/flower_1"}
    assert {p.split("/")[0] for p in listed("--under", "first/")} == {"first"}
    assert set(listed("--since", middle)) == {r.path for r in rows if r.indexed_at >= middle}
    assert listed("--label", "second/china_1", "--under", "first") == []
    bad = runner.invoke(app, ["query", query, "--index-dir", str(directory), "--since", "yesterday"])
    assert bad.exit_code == 1 and "since must be a date or time in ISO 8601" in bad.output and len(bad.output.strip().splitlines()) == 1


def test_filters_are_checked_and_normalised():
    assert normalised_under("./bags/2024/") == "bags/2024" and normalised_under("/") == "" and normalised_under(".") == ""
    assert normalised_since("2026-12-21") == "2026-12-21T00:00:00+00:00"
    assert normalised_since("2026-12-21T10:30+01:00") == "2026-12-21T09:30:00+00:00"
    with pytest.raises(RetrievalError, match="labels must be a sequence"):
        QueryConfig(labels="bag").validate()
    with pytest.raises(RetrievalError, match="ISO 8601"):
        QueryConfig(since="21/12/2026").validate()
    assert QueryConfig(labels=("a", "b", "a")).validate().labels == ("a", "b")
    assert admitted(np.array([2, 5, 9]), [1, 2, 9, 10]) == [False, True, True, False]
    assert admitted(np.zeros(0, np.int64), [1]) == [False] and admitted(None, [1]) == [True]


def unit(rows: np.ndarray) -> np.ndarray:
    return (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("share", [0.01, 0.3])
def test_a_compressed_first_stage_finds_the_best_of_the_images_a_filter_keeps(monkeypatch, share):
    """4,000 vectors in a compressed index, ids with gaps, some removed and some appended
    apart (as a reader keeps them): the filtered top 20 holds only allowed ids, none
    removed, and nearly the exact filtered top 20 (a few allowed: every one scored; many:
    the inverted file scans more lists)."""
    monkeypatch.setattr(vector_index, "FEW_ALLOWED", 100)  # 40 of 4,000 is "few", 1,200 is not
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(40, 96))
    vectors = unit(centres[rng.integers(40, size=4000)] + 0.6 * rng.normal(size=(4000, 96)))
    ids = np.arange(4000, dtype=np.int64) * 2 + 1
    index = VectorIndex.compressed(vectors[:3000], 4000)
    index.add(ids[:3800], vectors[:3800])
    index.remove(ids[:50])
    index.keep_appends_apart()
    index.add(ids[3800:], vectors[3800:])
    allowed = np.sort(rng.choice(ids, int(share * len(ids)), replace=False))
    recalls = []
    for q in range(20):
        query = unit(vectors[[q * 150 + 7]] + 0.3 * rng.normal(size=(1, 96)))
        scores, found = index.search(query, 20, allowed)
        assert set(found) <= set(allowed) and not set(found) & set(ids[:50]) and len(found) == 20
        alive = allowed[~np.isin(allowed, ids[:50])]
        exact = alive[np.argsort(-(vectors[(alive - 1) // 2] @ query[0]))[:20]]
        recalls.append(len(set(found) & set(exact)) / 20)
    assert np.mean(recalls) >= 0.9, recalls


def test_an_exact_first_stage_searches_only_the_allowed_ids():
    rng = np.random.default_rng(2)
    vectors = unit(rng.normal(size=(500, 32)))
    index = VectorIndex.exact(32)
    index.add(np.arange(500, dtype=np.int64) * 3, vectors)
    allowed = np.arange(0, 1500, 30, dtype=np.int64)
    scores, found = index.search(vectors[:1], 10, allowed)
    truth = allowed[np.argsort(-(vectors[allowed // 3] @ vectors[0]))[:10]]
    assert list(found) == list(truth) and np.allclose(scores, np.sort(vectors[allowed // 3] @ vectors[0])[::-1][:10], atol=1e-5)
    assert len(index.search(vectors[:1], 10, np.zeros(0, np.int64))[1]) == 0
