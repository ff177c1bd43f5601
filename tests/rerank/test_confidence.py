"""Calibrated verification: chance levels, confident hits, honest "not found", and the
second pass of whole-photo queries."""

from __future__ import annotations

import numpy as np
import pytest

import shutil
from pathlib import Path

import cv2
from conftest import SHARED, require
from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset
from dalf_model.image_io import load_image
from dalf_retrieval import engine as engine_module
from dalf_retrieval import rerank as rerank_module
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import NoFeaturesError
from dalf_retrieval.rerank.confidence import (
    CONFIDENT_SIGNIFICANCE, MIN_CONFIDENT_VERIFIED, chance_pass_probability, confidence_line, crowding, is_confident,
    significance, away_from_border,
)
from dalf_model import Features
from dalf_retrieval.rerank.region import (
    MAX_REGION_FRACTION, REGION_UPSCALE, WHOLE_PHOTO_PASSES, Region, enlargement, passes, second_pass, tiled_features, verified_region,
    whole_photo,
)
from dalf_retrieval.rerank.verify import consistent_matches, shared_neighbours
from dalf_retrieval.scan import scan_images


def test_chance_level_matches_a_simulation_of_random_matches():
    """The model is the shared-neighbours test's; the locally affine test only removes more,
    so the significance of a chance pair is, if anything, overstated."""
    rng = np.random.default_rng(0)
    for matches in (30, 100, 400):
        pairs = [(rng.uniform(0, 500, (matches, 2)), rng.uniform(0, 500, (matches, 2))) for _ in range(60)]
        first = np.mean([shared_neighbours(q, c).mean() for q, c in pairs])
        assert first == pytest.approx(chance_pass_probability(matches), abs=0.01)
        assert np.mean([consistent_matches(q, c).mean() for q, c in pairs]) <= first
    assert chance_pass_probability(8) == 0.0  # too few to verify


def test_significance_grows_with_the_count_and_a_chance_count_is_not_significant():
    assert significance(0, 100) == 0.0
    assert significance(5, 100) < significance(20, 100) < significance(40, 100)
    for matches in (30, 100, 200):  # about one verified by chance
        typical = max(1, round(matches * chance_pass_probability(matches)))
        assert significance(typical, matches) < 1.0
    assert is_confident(100, 200) and not is_confident(MIN_CONFIDENT_VERIFIED - 1, 20)


def test_a_query_crowded_past_its_budget_needs_a_higher_line():
    """Four budgets of keypoints (the tiled second pass) double the line; at or under the
    budget it is the calibrated one."""
    assert crowding(700, 1024) == crowding(1024, 1024) == 1.0 and crowding(4096, 1024) == 4.0
    assert confidence_line(1.0) == CONFIDENT_SIGNIFICANCE and confidence_line(4.0) == pytest.approx(2 * CONFIDENT_SIGNIFICANCE)
    verified = next(v for v in range(MIN_CONFIDENT_VERIFIED, 200) if significance(v, 150) >= CONFIDENT_SIGNIFICANCE)
    assert is_confident(verified, 150) and is_confident(verified, 150, crowding=1.0)
    assert not is_confident(verified, 150, crowding=4.0)  # the same count, four times the query's keypoints
    assert is_confident(next(v for v in range(verified, 300) if significance(v, 150) >= 2 * CONFIDENT_SIGNIFICANCE), 150, crowding=4.0)


def test_points_near_the_border_are_no_evidence():
    points = np.array([[1, 1], [100, 1], [50, 50], [318, 120], [300, 228], [20, 120]], np.float32)
    assert away_from_border(points, (240, 320)).tolist() == [False, False, True, False, False, True]


def test_region_of_verified_matches():
    points = np.array([[100, 100], [140, 100], [100, 130], [140, 130]] * 3, np.float32)
    region = verified_region(points, (480, 640))
    assert region is not None and region.x0 < 100 < 140 < region.x1 and region.y0 < 100 < 130 < region.y1
    assert verified_region(points[:3], (480, 640)) is None  # too few
    spread = np.array([[0, 0], [639, 479], [0, 479], [639, 0]] * 3, np.float32)
    assert verified_region(spread, (480, 640)) is None  # most of the photo: no second pass
    assert MAX_REGION_FRACTION < 1


def test_a_region_is_enlarged_twice_but_never_past_the_first_pass_image():
    small, wide = Region(100, 100, 300, 250), Region(0, 100, 400, 400)
    assert enlargement(small, 640, 1600, within_photo=True) == REGION_UPSCALE  # 200 px -> 400
    assert enlargement(wide, 640, 1600, within_photo=True) == pytest.approx(640 / 400)  # the photo's 640 px at most
    assert enlargement(whole_photo((480, 640)), 640, 1600, within_photo=False) == REGION_UPSCALE  # the photo, to max_side
    assert enlargement(whole_photo((480, 640)), 640, 1000, within_photo=False) == pytest.approx(1000 / 640)
    seen_at = 1600 / 3200  # a photo past max_side: the first pass saw it at half size
    assert enlargement(small, 3200, 1600, within_photo=True) == pytest.approx(REGION_UPSCALE * seen_at)
    assert enlargement(whole_photo((2400, 3200)), 3200, 1600, within_photo=False) == pytest.approx(seen_at)  # not enlarged


def test_tiles_each_get_their_own_budget_and_their_keypoints_land_where_they_were_found():
    """A fake extractor that keeps its ``budget`` best points of a lattice, away from the
    tile's border, and describes each by the pixel it lies on: an image whose pixels say where
    they are then shows every tiled keypoint mapped back to its own pixel, once."""
    height, width, budget, border = 300, 400, 50, 6
    ys, xs = np.mgrid[0:height, 0:width]
    image = np.dstack([xs, ys]).astype(np.float32)
    calls = []

    def extract(tile: np.ndarray) -> Features:
        calls.append(tile.shape[:2])
        lattice = np.stack(np.meshgrid(np.arange(border, tile.shape[1] - border, 7), np.arange(border, tile.shape[0] - border, 7)), -1).reshape(-1, 2)
        seen = tile[lattice[:, 1], lattice[:, 0]]
        scores = np.sin(seen[:, 0] * 0.37 + seen[:, 1] * 0.11).astype(np.float32)  # the same point scores the same in any tile
        best = np.argsort(-scores)[:budget]
        descriptors = np.zeros((len(best), 128), np.float32)
        descriptors[:, :2] = seen[best]
        return Features(lattice[best].astype(np.float32), scores[best], descriptors, tile.shape[:2])

    features = tiled_features(image, extract, 2)
    assert len(calls) == 4 and all(h > height / 2 and w > width / 2 for h, w in calls)  # each cell widened by the overlap
    assert budget < len(features) <= 4 * budget  # a budget per tile
    assert np.array_equal(features.keypoints, features.descriptors[:, :2])  # each point at the pixel it was found on
    assert len({tuple(point) for point in features.keypoints}) == len(features)  # none twice
    assert (np.diff(features.scores) <= 0).all() and features.image_size == (height, width)
    quadrants = {(int(x >= width // 2), int(y >= height // 2)) for x, y in features.keypoints}
    assert quadrants == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert len(tiled_features(np.zeros((60, 80, 2), np.float32), lambda tile: Features.empty(tile.shape[:2]), 2)) == 0


def test_each_whole_photo_pass_enlarges_further_or_is_not_made():
    """A whole photo's passes enlarge it twice in 2 x 2 tiles, then three times in 3 x 3, each
    capped at ``max_side``; a pass that would enlarge no more than the one before is not made,
    nor a third, and a region or a mask has one pass."""
    def made_passes(size: tuple[int, int], max_side: int = 1600, points=None, mask=None) -> list[list[tuple[int, int]]]:
        made, shapes = [], []
        for _ in passes(np.zeros((*size, 3), np.uint8), size, points, max_side,
                        lambda crop, _: shapes.append(crop.shape[:2]) or Features(np.full((1, 2), 5, np.float32), np.ones(1, np.float32),
                                                                                 np.zeros((1, 128), np.float32), crop.shape[:2]), mask):
            made.append(shapes[:])
            shapes.clear()
        assert second_pass(np.zeros((*size, 3), np.uint8), size, points, max_side, lambda crop, _: None, mask, len(WHOLE_PHOTO_PASSES)) is None
        return made

    small = made_passes((480, 640))
    assert [len(shapes) for shapes in small] == [4, 9] and max(max(shape) for shape in small[1]) < 1600 / 2
    assert [len(shapes) for shapes in made_passes((900, 1200))] == [4]  # 1.33x twice over: the cap, reached at once
    assert made_passes((1200, 1700)) == []  # past max_side already
    mask = np.zeros((480, 640), bool)
    mask[100:200, 100:200] = True
    assert [len(shapes) for shapes in made_passes((480, 640), mask=mask)] == [1]
    points = np.array([[100, 100], [180, 100], [100, 160], [180, 160]] * 3, np.float32)
    assert [len(shapes) for shapes in made_passes((480, 640), points=points)] == [1]


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    """3 objects x 3 views and a distractor, 320 x 240."""
    root = tmp_path_factory.mktemp("small")
    make_dataset(root, DatasetSpec(objects=3, views=3, distractors=1, size=(320, 240), seed=1))
    return root


@pytest.fixture(scope="module")
def collection(small_dataset, extractor, tmp_path_factory):
    """Views 1 and 2 of each object, indexed with their masks, and the second kanagawa
    print; views 0, the distractor and the first kanagawa print are not indexed."""
    kanagawa = require(SHARED / "data" / "real" / "kanagawa_2.png")
    shutil.copy(kanagawa, small_dataset / kanagawa.name)
    entries = [e for e in scan_images(small_dataset) if not e.key.endswith("view00.png")]
    engine = RetrievalEngine.create(tmp_path_factory.mktemp("idx") / "i", IndexConfig(vocab_size=40, sample=4000), extractor)
    engine.add([e.path for e in entries], root=small_dataset)
    yield engine
    engine.close()


def test_a_true_view_gets_a_confident_first_hit(collection, small_dataset):
    for mask in (None, np.ones((240, 320), bool)):  # the mask beside the file, then the whole photo
        hits = collection.query(require(SHARED / "data" / "real" / "kanagawa_1.png"), k=3)
        assert hits[0].path == "kanagawa_2.png" and hits[0].confident, hits[0]
        assert hits[0].significance >= CONFIDENT_SIGNIFICANCE
        for query in sorted(q for q in small_dataset.glob("*/view00.png") if (q.parent / "view01.png").exists()):
            hits = collection.query(query, k=3, mask=mask)
            assert hits[0].label == query.parent.name or not hits[0].confident, (query, hits[0])  # never confidently wrong


def test_a_flat_gray_image_gets_no_confident_hit(collection, small_dataset, extractor, tmp_path):
    gray = np.full((240, 320, 3), 128, np.uint8)
    with pytest.raises(NoFeaturesError):  # its keypoints are all on the border, which the index drops
        collection.query(gray, k=3)
    entries = [e for e in scan_images(small_dataset) if not e.key.endswith("view00.png")]
    config = IndexConfig(vocab_size=40, sample=4000, border_margin=0)
    with RetrievalEngine.create(tmp_path / "keeps-border", config, extractor) as keeps_border:
        keeps_border.add([e.path for e in entries], root=small_dataset)
        hits = keeps_border.query(gray, k=3)  # border keypoints alike in every image: still not confident
        assert hits and not any(h.confident for h in hits), hits


def test_a_photo_of_something_not_indexed_gets_no_confident_hit(collection, small_dataset):
    video = cv2.VideoCapture(str(require(SHARED / "data" / "real" / "deform_bag.mp4")))
    ok, frame = video.read()
    video.release()
    assert ok
    hits = collection.query(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), k=5)  # a bag, in a collection of prints
    assert hits and not any(h.confident for h in hits), hits
    for lonely in sorted(small_dataset.glob("distractor_*/view00.png")):  # a distractor left out of the index
        hits = collection.query(lonely, k=5)
        assert not any(h.confident for h in hits), hits


def test_the_second_pass_enlarges_the_photo_when_nothing_is_confident(collection, small_dataset, monkeypatch):
    """A whole photo without a confident best hit is extracted again enlarged twice (DALF is
    not scale invariant and the object may be small), in 2 x 2 tiles widened by a tenth of a
    cell, and, still without one, three times in 3 x 3 tiles, its pairs judged by the line of
    their crowding; with one, the region of its matches is."""
    shapes = []
    bounded = engine_module.bounded_features  # every extraction of the engine goes through it
    monkeypatch.setattr(engine_module, "bounded_features", lambda method, pixels, *rest: shapes.append(pixels.shape[:2]) or bounded(method, pixels, *rest))
    lonely = load_image(sorted(small_dataset.glob("distractor_*/view00.png"))[0])  # pixels: no mask file beside them
    hits = collection.query(lonely, k=5)
    three_times = [(height, width) for height in (264, 288, 264) for width in (352, 384, 352)]  # 960 x 720 in 3 x 3, inner sides widened
    assert shapes == [(240, 320)] + [(264, 352)] * 4 + three_times and not any(h.confident for h in hits)
    shapes.clear()
    matched, match = [], rerank_module.match_evidence
    monkeypatch.setattr(rerank_module, "match_evidence",
                        lambda query, *rest, **kw: matched.append((len(query), match(query, *rest, **kw))) or matched[-1][1])
    collection.query(lonely, k=5, keypoints=200)  # each tile its 200: together several budgets, each pair's line the higher
    assert len(shapes) == 14 and matched[0][0] <= 200 and matched[-1][0] > 300
    assert all(seen.crowding == pytest.approx(max(1.0, keypoints / 200)) for keypoints, seen in matched)
    shapes.clear()
    collection.query(lonely, k=5, refine=False)
    assert shapes == [(240, 320)]
    shapes.clear()
    view = next(q for q in sorted(small_dataset.glob("*/view00.png")) if (q.parent / "view01.png").exists())
    hits = collection.query(view, k=3, mask=np.ones((240, 320), bool))  # a mask: one pass
    assert len(shapes) == 1
    shapes.clear()
    big = cv2.resize(lonely, (1700, 1275))
    collection.query(big, k=5)  # past max_side already: enlarging it would not reach the detector
    assert shapes == [(1275, 1700)]


def test_a_masked_query_is_queried_again_on_its_mask_enlarged(collection, small_dataset, monkeypatch):
    """A small mask's box (padded) is extracted again enlarged, as far as the photo's own size,
    with the mask enlarged too; what the second pass verified lies inside the mask, in the
    photo's pixels."""
    from dalf_retrieval.rerank.region import PAD_PIXELS

    seen = []
    bounded = engine_module.bounded_features
    monkeypatch.setattr(engine_module, "bounded_features",
                        lambda method, pixels, mask, *rest: seen.append((pixels.shape[:2], mask)) or bounded(method, pixels, mask, *rest))
    view = next(q for q in sorted(small_dataset.glob("*/view00.png")) if (q.parent / "view01.png").exists())
    mask = np.zeros((240, 320), bool)
    mask[70:170, 90:230] = True
    result = collection.query(view, k=5, mask=mask)
    box = (100 + 2 * PAD_PIXELS, 140 + 2 * PAD_PIXELS)
    factor = min(2.0, 320 / max(box))
    assert [shape for shape, _ in seen] == [(240, 320), (round(box[0] * factor), round(box[1] * factor))]
    enlarged_mask = seen[1][1]
    assert enlarged_mask.shape == seen[1][0] and enlarged_mask.mean() == pytest.approx(100 * 140 / (box[0] * box[1]), abs=0.02)
    second = {i for i, side in result.query_side.items() if side is not result.features}
    assert second, "the enlarged mask should verify more matches for some hit"
    for image_id in second:
        points = result.matches_for(image_id, collection.stored(image_id)[1])[0]
        assert ((points >= [89, 69]) & (points <= [230, 170])).all()
    seen.clear()
    collection.query(view, k=5, mask=mask, refine=False)
    assert len(seen) == 1
