"""Where each miss is lost: the engine's trace of a query (``QueryConfig.trace``) and the
benchmark's attribution of every relevant view missing from a top K to one stage."""

from __future__ import annotations

import json

import pytest

from dalf_retrieval.benchmark import BenchmarkConfig, run_benchmark
from dalf_retrieval.benchmark.losses import STAGES, losses, summary
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.results import QueryTrace
from dalf_retrieval.samples import make_sample_collection
from fake_method import FakeMethod


def traced(stages: list[tuple[str, list[int]]], first_stage: list[list[int]], verified: dict[int, int]) -> QueryTrace:
    ids = {i for _, ranking in stages for i in ranking} | {i for ranking in first_stage for i in ranking}
    return QueryTrace(1000, first_stage, stages, verified, {i: f"v{i}" for i in ids})


def test_each_miss_is_given_the_stage_that_lost_it():
    first = [9, 1, 2, 3, 4, 5, 6, 7, 8]  # by cosine; 3 images re-ranked (the shortlist) below
    trace = traced(
        [("first stage", first), ("verification", [1, 2, 3, 9, 4, 5, 6, 7, 8]), ("links", [1, 10, 2, 3, 9, 4, 5, 6, 7, 8]),
         ("second pass", [1, 11, 10, 2, 3, 9, 4, 5])],
        [first, [11, 1, 2]], {1: 30, 2: 12, 9: 4, 10: 20, 11: 25})
    found = {loss.view: loss for loss in losses("q", trace, {"v1", "v9", "v2", "v3", "v7", "v99"}, k=3)}
    assert "v1" not in found and set(found) == {"v9", "v2", "v3", "v7", "v99"}
    assert found["v9"].stage == "verification"  # first by cosine, out-scored once verified
    assert found["v2"].stage == "second pass"  # in the top 3 after links, pushed out by the merge
    assert found["v3"].stage == "links" and found["v3"].first_stage_rank == 4  # in the top 3 after verification only
    assert found["v7"].stage == "first stage" and found["v7"].first_stage_rank == 8 and found["v7"].verified is None
    assert found["v99"].stage == "first stage" and found["v99"].first_stage_rank is None  # beyond the trace's depth
    assert found["v9"].verified == 4 and found["v9"].last_shown_verified == 20  # the 3rd hit (10) verified 20
    assert found["v2"].first_stage_rank == 3  # its best over both passes
    counted = summary(list(found.values()), views=6)
    assert counted["by_stage"] == {"first stage": 2, "verification": 1, "expansion": 0, "links": 1, "second pass": 1}
    assert counted["missed"] == 5 and counted["first_stage_median_rank"] == 8 and counted["first_stage_beyond_depth"] == 1


def test_the_engine_traces_every_stage_and_its_last_is_the_answer(tmp_path):
    root = tmp_path / "db"
    make_sample_collection(root, objects_per_photo=2, views=2)
    with RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="fake", vocab_size=20, sample=2000), FakeMethod()) as engine:
        engine.index_folder(root)
        query = root / "china_0" / "view1.png"
        assert engine.query(query, k=3).trace is None  # only when asked
        for refine in (False, True):
            result = engine.query(query, k=3, trace=True, refine=refine)
            trace = result.trace
            names = [name for name, _ in trace.stages]
            assert names[:2] == ["first stage", "verification"] and set(names) <= set(STAGES)
            assert [trace.paths[i] for i in trace.stages[-1][1][:3]] == [h.path for h in result]
            assert sorted(trace.first_stage[0]) == sorted(trace.paths) == list(range(1, 9))  # depth beyond the 8 images
            assert all(trace.verified[h.id] == h.verified for h in result)
            assert names.count("second pass") == len(trace.first_stage) - 1 and ("second pass" in names) <= refine  # a stage a pass


@pytest.fixture(scope="module")
def crowded(tmp_path_factory):
    """More database images than a top 20 holds, so that some relevant views are missed."""
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset

    root = tmp_path_factory.mktemp("crowded")
    make_dataset(root, DatasetSpec(objects=8, views=4, distractors=12, size=(160, 120), seed=2, preset="hard"))
    return root


def test_the_benchmark_counts_each_miss_once_by_stage(crowded, tmp_path):
    config = BenchmarkConfig(vocab_size=20, sample=1000, query_masks=False, encodings=("sqrt-tfidf",))  # one index, not one per encoding
    results, paths = run_benchmark(crowded, ["sift"], tmp_path / "out", config=config)
    from dalf_retrieval.benchmark.dataset import load_dataset

    dataset = load_dataset(crowded)
    rankings = results[0].encodings["sqrt-tfidf"].rankings
    missed = sum(len(set(dataset.relevant(q)) - set(rankings[q][:20])) for q in dataset.queries)
    counted = json.loads(paths["results.json"].read_text())["methods"]["sift"]["sqrt-tfidf"]["missed_by_stage"]
    assert missed > 0 and counted["missed"] == missed == sum(counted["by_stage"].values())
    assert counted["views"] == sum(len(dataset.relevant(q)) for q in dataset.queries)
    assert "Where the relevant views left out of the top 20 were lost" in paths["results.md"].read_text()
