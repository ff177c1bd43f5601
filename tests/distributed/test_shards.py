"""A collection of shards on a local Ray instance (``distributed.shards``): two shards answer
as one index holding both halves, a shard that is down makes a partial answer that names it
(all down: an error), shards whose features differ are refused, a shard runs on the Ray node
it names, and ``query --shards``, ``identify --shards`` / ``serve --shards`` on the command line.

One Ray instance (2 CPUs) for the session, shared with tests/test_distributed.py (``local_ray``
in tests/conftest.py); the command-line and service tests run in this process and use it too
(a collection uses the Ray instance it finds), so that Ray starts once. Each collection starts
an actor per shard (a few seconds).

The data: a ``make-dataset`` dataset of 6 objects (4 views, 200 x 150) and 4 distractors: 6
queries (each object's first view, with its mask) and 22 database images, split in halves by
object folder (a shard is a folder of images on a machine). Every index is built from features
extracted once (``add_features``), as ``dalf-retrieve index`` would build it. What a collection
does with its shards' answers (merging, the second pass, links, shards down or refused) is the
same whatever the features, so those tests run on SIFT, some thirty times cheaper; the
command-line test runs on DALF, the engine's method, loaded as the command loads it.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from dalf_model.image_io import load_image
from dalf_retrieval.cli import app as cli
from dalf_retrieval.distributed import Collection, ShardsDownError, ShardSpec
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import IndexNotFoundError, RetrievalError
from dalf_retrieval.methods import DALFMethod, bounded_features, make_method
from dalf_retrieval.server import create_app

pytestmark = pytest.mark.slow  # Ray: a local instance, an actor process per shard

# links off: the fused score is then exactly verified + cosine (see assert_same_ranking)
# full stored features: compact shards would each train their own codec (docs/shards.md), and the
# comparison below is exact
EXACT = IndexConfig(method="sift", vocab_size=64, sample=6000, links=0, stored_features="full")
LINKED = replace(EXACT, links=IndexConfig().links)  # the engine's default links
DALF_EXACT = replace(EXACT, method="dalf", precision="float32")
K = 20
runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from dalf_retrieval.benchmark.dataset import load_dataset
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset

    root = tmp_path_factory.mktemp("dataset")
    make_dataset(root, DatasetSpec(objects=6, views=4, distractors=4, size=(200, 150), seed=2))
    data = load_dataset(root)
    assert len(data.queries) == 6 and len(data.database) == 22
    return data


@pytest.fixture(scope="module")
def method():
    return make_method("sift", EXACT.top_k)


def features_of(dataset, method) -> dict:
    """``method``'s features of the database images, as every index here stores them."""
    return {key: bounded_features(method, load_image(dataset.entries[key].path), dataset.entries[key].mask, EXACT.mask_margin,
                                  EXACT.max_side, EXACT.border_margin) for key in dataset.database}


@pytest.fixture(scope="module")
def features(dataset, method) -> dict:
    return features_of(dataset, method)


def build(directory: Path, keys: list[str], config: IndexConfig, dataset, features, method) -> Path:
    with RetrievalEngine.create(directory, config, method) as engine:
        engine.add_features([dataset.entries[k] for k in keys], {k: features[k] for k in keys}, dataset.root)
    return directory


def halves(dataset) -> tuple[list[str], list[str]]:
    """The database split by object folder: every other folder in each half."""
    labels = sorted({dataset.labels[k] for k in dataset.database})
    first = set(labels[::2])
    return [k for k in dataset.database if dataset.labels[k] in first], [k for k in dataset.database if dataset.labels[k] not in first]


def indexes(tmp_path_factory, config: IndexConfig, dataset, features, method) -> tuple[Path, Path, Path]:
    """One index of the whole database, and the two halves' shards."""
    root = tmp_path_factory.mktemp("indexes")
    a, b = halves(dataset)
    return (build(root / "one", dataset.database, config, dataset, features, method),
            build(root / "shard_a", a, config, dataset, features, method), build(root / "shard_b", b, config, dataset, features, method))


@pytest.fixture(scope="module")
def exact(tmp_path_factory, dataset, features, method):
    return indexes(tmp_path_factory, EXACT, dataset, features, method)


@pytest.fixture(scope="module")
def linked(tmp_path_factory, dataset, features, method):
    return indexes(tmp_path_factory, LINKED, dataset, features, method)


@pytest.fixture(scope="module")
def dalf_exact(tmp_path_factory, dataset, extractor):
    """The same indexes on DALF's features (float32)."""
    dalf = DALFMethod(extractor, top_k=DALF_EXACT.top_k)
    return indexes(tmp_path_factory, DALF_EXACT, dataset, features_of(dataset, dalf), dalf), dalf


def assert_same_ranking(one: list, collection: list, full: list) -> None:
    """The collection's top ``K`` equals the one index's, ties aside.

    A tie: hits with the same verified count. With links off, a hit's fused score is its
    verified count plus its first-stage cosine (in [0, 1]), so hits come in the order of their
    counts and, within a count, of the cosine, which each shard computes with its own
    vocabulary and idf (trained on its half alone), not the one index's. So within a tie the
    order is not compared, nor which of a tie at rank ``K`` make the cut (those that do must be
    images of that count in the one index's ranking of every image, ``full``). Everything else
    is compared exactly: the sequence of verified counts, and for each image its path, label,
    verified count, significance, confident flag and the score's integer part (its count)."""
    assert [h.verified for h in collection] == [h.verified for h in one]
    by_path = {h.path: h for h in full}
    cut = one[-1].verified if len(full) > len(one) else None
    for count in {h.verified for h in one}:
        mine, theirs = {h.path for h in collection if h.verified == count}, {h.path for h in one if h.verified == count}
        if count == cut:
            assert mine <= {h.path for h in full if h.verified == count}
        else:
            assert mine == theirs
    for h in collection:
        same = by_path[h.path]
        assert (h.label, h.verified, h.significance, h.confident, h.absolute_path) == (
            same.label, same.verified, same.significance, same.confident, same.absolute_path)
        assert 0 <= h.score - h.verified <= 1 + 1e-6 and 0 <= same.score - same.verified <= 1 + 1e-6


def shard_of(collection_hit, dataset) -> str:
    a, _ = halves(dataset)
    return "shard_a" if collection_hit.path in a else "shard_b"


def test_two_shards_answer_as_one_index_of_both_halves(local_ray, exact, dataset, method):
    """Every query, with its mask and as a whole photo (the engine's second pass, placed on
    the merged best hit's verified matches, extracted here); re-ranking 100 candidates, more
    than either index holds, so that the one index and each shard verify every image.

    A whole photo whose confident best hit is tied (two images with its count) is left out:
    the second pass is placed on the best hit's matches, and which of the tie is first is the
    cosine's choice."""
    one_dir, a, b = exact
    compared = 0
    with RetrievalEngine.open(one_dir, method) as one, Collection([a, b], feature_method=method) as collection:
        assert [s["images"] for s in collection.describe()] == [len(halves(dataset)[0]), len(halves(dataset)[1])]
        for key in dataset.queries:
            path = dataset.entries[key].path
            for image in (path, load_image(path)):  # the file (its mask beside it), the whole photo
                full = one.query(image, k=len(dataset.database)).hits  # every image, re-ranked
                tied = sum(h.verified == full[0].verified for h in full) > 1 and full[0].confident
                if isinstance(image, np.ndarray) and tied:
                    continue
                result = collection.query(image, k=K)
                assert all(s.answered and s.error is None for s in result.shards) and not result.missing
                assert [h.rank for h in result.hits] == list(range(1, K + 1))
                assert all(h.shard == str(a if shard_of(h, dataset) == "shard_a" else b) for h in result.hits)
                assert_same_ranking(full[:K], result.hits, full)
                compared += 1
    assert compared >= 10


def test_with_links_every_confident_hit_of_one_index_is_found(local_ray, linked, dataset, method):
    """Links are made within a shard (a shard links its own images), so a view reached
    through a link in the one index is reached in the collection when its anchor is in its
    shard; every confident hit of the one index is found, with the same verified matches.
    Each query with its mask, extracted once for both (whole photos: the test above)."""
    one_dir, a, b = linked
    found = 0
    with RetrievalEngine.open(one_dir, method) as one, Collection([a, b], feature_method=method) as collection:
        for key in dataset.queries:
            path = dataset.entries[key].path
            features = one.query(path).features
            expected = {h.path: h for h in one.query(features, k=K) if h.confident}
            got = {h.path: h for h in collection.query(features, k=K).hits}
            assert set(expected) <= set(got)
            for name, h in expected.items():
                assert (got[name].verified, got[name].significance, got[name].confident) == (h.verified, h.significance, True)
            found += len(expected)
    assert found >= 5  # the queries do find their views (5 confident hits of 6 queries on SIFT)


def test_a_shard_that_is_down_gives_a_partial_answer_and_all_down_an_error(local_ray, exact, dataset, method):
    one_dir, a, b = exact
    query = dataset.entries[dataset.queries[0]].path
    own = dataset.database[-1]  # an indexed image as the query: itself first, unless left out
    with Collection([a, b], feature_method=method) as collection:
        assert collection.query(dataset.entries[own].path, k=3).hits[0].path == own
        assert own not in [h.path for h in collection.query(dataset.entries[own].path, k=K, exclude_self=True).hits]
        with pytest.raises(RetrievalError, match="a collection's answer has no trace"):
            collection.query(query, trace=True)
        whole = collection.query(query, k=K)
        local_ray.kill(collection.shards[1].actor)
        partial = collection.query(query, k=K)
        status = {s.directory: s for s in partial.shards}
        assert status[str(a)].answered and not status[str(b)].answered and "its Ray actor is gone" in status[str(b)].error
        assert [s.directory for s in partial.missing] == [str(b)]
        kept = [h.path for h in whole.hits if h.shard == str(a)]
        assert [h.path for h in partial.hits][: len(kept)] == kept and all(h.shard == str(a) for h in partial.hits)
        collection.timeout = 1e-4  # as if the other did not answer in time
        with pytest.raises(ShardsDownError, match="no shard answered") as down:
            collection.query(query, k=K)
        assert f"{a}: no answer within 0.0001 s" in str(down.value) and f"{b}: " in str(down.value)


def test_a_shard_unopenable_or_off_its_node_is_down_from_the_start(local_ray, exact, dataset, method, tmp_path):
    one_dir, a, b = exact
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "index.sqlite").write_bytes(b"this is not an SQLite database" * 100)
    here = local_ray.util.get_node_ip_address()
    shards = [ShardSpec(str(a), here), ShardSpec(str(damaged)), ShardSpec(str(b), "203.0.113.9")]
    with Collection(shards, feature_method=method) as collection:
        described = collection.describe()
        assert described[0]["node"] == here and described[0]["error"] is None  # placed on its node
        assert "damaged or not an SQLite database" in described[1]["error"]
        assert described[2]["error"] == "no live Ray node at 203.0.113.9"
        result = collection.query(dataset.entries[dataset.queries[0]].path, k=5)
        assert [s.answered for s in result.shards] == [True, False, False] and all(h.shard == str(a) for h in result.hits)
        assert result.shards[2].error == "no live Ray node at 203.0.113.9"


def test_a_shard_too_slow_to_start_is_down_then_joins_once_it_answers(local_ray, exact, dataset, method, monkeypatch):
    one_dir, a, b = exact
    real_wait = local_ray.wait
    limit = 60.0  # the first shard's real start must fit in it on a loaded machine (7.5 s did not, once)

    def slow_second(refs, num_returns=1, timeout=None):  # the start's wait: the second shard has not answered yet
        ready, rest = real_wait(refs, num_returns=num_returns, timeout=timeout)
        return (ready[:1], rest + ready[1:]) if timeout == limit else (ready, rest)

    monkeypatch.setattr(local_ray, "wait", slow_second)
    query = dataset.entries[dataset.queries[0]].path
    with Collection([a, b], feature_method=method, start_timeout=limit) as collection:  # started with one shard up
        assert collection.shards[1].failure == "no answer within 60 s to start" and collection.shards[0].failure is None
        monkeypatch.setattr(local_ray, "wait", real_wait)
        first = collection.query(query, k=K)  # the second shard has answered since: it joins
        assert [s.answered for s in first.shards] == [True, True] and collection.describe()[1]["error"] is None
        assert collection.describe()[1]["images"] > 0 and {h.shard for h in first.hits} == {str(a), str(b)}


def test_shards_that_are_not_indexes_or_differ_in_features_are_refused(local_ray, exact, dataset, tmp_path):
    one_dir, a, b = exact
    with pytest.raises(IndexNotFoundError, match=f"shard {tmp_path}: no index here"):
        Collection([a, tmp_path])  # refused before any actor starts
    orb = tmp_path / "orb"
    with RetrievalEngine.create(orb, IndexConfig(method="orb", vocab_size=8, sample=80)) as engine:
        engine.add([dataset.entries[k].path for k in dataset.database[:4]], root=dataset.root)
    result = runner.invoke(cli, ["query", "--shards", str(a), "--shards", str(orb), str(dataset.entries[dataset.queries[0]].path)])
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
    assert result.output.startswith(f"error: shard {orb}: built with other features")
    for args, message in [(["--shards", str(tmp_path / "none")], f"shard {tmp_path / 'none'}: no index here"),  # found by its actor
                          (["--shards", str(tmp_path)], "no index here"), (["--collection", str(tmp_path / "x.txt")], "cannot read"),
                          (["--shards", str(a), "--explain", str(tmp_path)], "--explain is not available on a collection")]:
        result = runner.invoke(cli, ["query", *args, str(dataset.entries[dataset.queries[0]].path)])
        assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1 and message in result.output, result.output


def test_query_command_on_a_collection(local_ray, dalf_exact, dataset, tmp_path):
    """On DALF's shards: the command loads DALF as a user's would."""
    (one_dir, a, b), method = dalf_exact
    listing = tmp_path / "collection.txt"
    listing.write_text(f"# two halves\n{a} {local_ray.util.get_node_ip_address()}\n{os.path.relpath(b, tmp_path)}\n")
    queries = [str(dataset.entries[k].path) for k in dataset.queries[:2]]
    result = runner.invoke(cli, ["query", "--collection", str(listing), *queries, "--json", "-k", "5"])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    with RetrievalEngine.open(one_dir, method) as one:
        for line, query in zip(lines, queries):
            assert line["query"] == query and [s["answered"] for s in line["shards"]] == [True, True]
            assert [s["directory"] for s in line["shards"]] == [str(a), str(b)] and all(s["error"] is None for s in line["shards"])
            expected = one.query(query, k=5).hits
            assert [h["verified"] for h in line["hits"]] == [h.verified for h in expected]
            assert {h["shard"] for h in line["hits"]} <= {str(a), str(b)} and line["hits"][0]["confident"]
    assert "2 of 2 shards started, 22 images" in result.stderr
    text = runner.invoke(cli, ["query", "--shards", str(a), "--shards", str(b), queries[0], "-k", "3"])
    assert text.exit_code == 0, text.output
    header, *rows = text.stdout.splitlines()
    assert header.split() == ["rank", "score", "verified", "sig", "hit", "shard", "path", "[label]"] and len(rows) == 3
    assert rows[0].split()[5] in ("1", "2") and rows[0].split()[6] == lines[0]["hits"][0]["path"]
    found = runner.invoke(cli, ["identify", "--shards", str(a), "--shards", str(b), queries[0], "--json", "-k", "2"])
    assert found.exit_code == 0, found.output
    first = json.loads(found.stdout)["objects"][0]  # the objects of the merged hits: the query's own first
    assert first["label"] == dataset.labels[dataset.queries[0]] and first["confident"] and {v["shard"] for v in first["views"]} <= {str(a), str(b)}


def test_serve_command_answers_queries_on_a_collection_over_http(local_ray, exact, dataset, monkeypatch):
    """``serve --shards``: the settings it makes serve the collection (the real server's
    loop replaced by FastAPI's TestClient), read-only, with each shard's status; with one
    shard's actor killed, the answer is partial and says so."""
    from dalf_retrieval.server import run

    one_dir, a, b = exact
    query = dataset.entries[dataset.queries[0]].path
    answers = {}

    def serve_in_test(settings, log_level="warning", announce=None):
        with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
            def ask() -> dict:
                return client.post("/api/query", params={"k": 5}, files={"image": (query.name, query.read_bytes(), "image/png")})

            answers.update(whole=ask(), health=client.get("/healthz"), info=client.get("/api/info"),
                           write=client.post("/api/images/paths", json={"paths": ["x"]}), page=client.get("/"))
            local_ray.kill(client.app.state.service.collection.shards[0].actor)
            answers["partial"] = ask()

    monkeypatch.setattr(run, "serve", serve_in_test)
    result = runner.invoke(cli, ["serve", "--shards", str(a), "--shards", str(b)])
    assert result.exit_code == 0, result.output
    assert answers["whole"].status_code == 200, answers["whole"].text
    body = answers["whole"].json()
    assert [s["answered"] for s in body["shards"]] == [True, True] and body["query_id"] is None
    assert body["hits"][0]["shard"] in (str(a), str(b)) and body["hits"][0]["confident"] and body["hits"][0]["thumbnail"] is None
    assert answers["health"].json()["index"] == "ready" and answers["write"].status_code in (404, 405)
    page = answers["page"]  # a person opening the address: what is served, and where the API is; not raw JSON
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "a collection of 2 shards" in page.text and 'href="/docs"' in page.text and str(a) in page.text
    info = answers["info"].json()
    assert info["server"]["writes"] == "off" and [s["directory"] for s in info["shards"]] == [str(a), str(b)]
    partial = answers["partial"].json()
    assert [s["answered"] for s in partial["shards"]] == [False, True] and "its Ray actor is gone" in partial["shards"][0]["error"]
    assert partial["hits"] and all(h["shard"] == str(b) for h in partial["hits"])
