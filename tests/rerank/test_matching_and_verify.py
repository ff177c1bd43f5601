"""Re-ranking: matching, the deformation-tolerant verifier, and the engine's use of them."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dalf_model import Features
from dalf_model.image_io import load_image, load_mask
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.errors import RetrievalError
from dalf_retrieval.rerank import Evidence, Scored, verified_matches
from dalf_retrieval.rerank.expansion import MIN_VERIFIED, expanded_vector, trusted
from dalf_retrieval.rerank.matching import mutual_matches
from dalf_retrieval.rerank.verify import consistent_matches, locally_affine, shared_neighbours
from dalf_retrieval.scan import scan_images


def test_mutual_matches_need_mutuality_and_the_ratio():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]], np.float32)
    b = np.array([[0.1, 0.0], [1.0, 0.1], [0.105, 0.0]], np.float32)
    pairs = mutual_matches(a, b, ratio=0.9)
    assert pairs.tolist() == [[1, 1]]  # 0 <-> 0 is mutual but fails the ratio (b0 and b2 both close)
    assert mutual_matches(a, b, ratio=1.0).tolist() == [[0, 0], [1, 1]]
    assert mutual_matches(a[:1], b).shape == (0, 2)


def _mutual_by_definition(a: np.ndarray, b: np.ndarray, ratio: float) -> list[list[int]]:
    distances = ((a[:, None, :].astype(np.float64) - b[None, :, :]) ** 2).sum(-1)
    pairs = []
    for row, column in enumerate(distances.argmin(1)):
        nearest, second = np.sort(distances[row])[:2]
        if distances[:, column].argmin() == row and nearest <= ratio * ratio * second:
            pairs.append([row, int(column)])
    return pairs


def test_mutual_matches_are_those_of_the_definition_ties_included():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(300, 16)).astype(np.float32)
    b = np.concatenate([a[:120] + rng.normal(0, 0.3, (120, 16)).astype(np.float32), rng.normal(size=(60, 16)).astype(np.float32)])
    a[200:210] = a[100:110]  # twins in a: both at their column's minimum, the first row is b's nearest
    assert mutual_matches(a, b, ratio=0.95).tolist() == _mutual_by_definition(a, b, 0.95)
    assert mutual_matches(b, a, ratio=1.0).tolist() == _mutual_by_definition(b, a, 1.0)
    bits = rng.integers(0, 2, (200, 12)).astype(np.float32)  # binary descriptors: ties in rows and columns alike
    other = np.where(rng.random((150, 12)) < 0.1, 1 - bits[:150], bits[:150])
    assert mutual_matches(bits, other, ratio=1.0).tolist() == _mutual_by_definition(bits, other, 1.0)
    assert mutual_matches(other, bits, ratio=0.95).tolist() == _mutual_by_definition(other, bits, 0.95)


def test_verifier_keeps_a_bent_grid_and_rejects_scrambled_matches():
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 300, (200, 2)).astype(np.float32)
    x, y = points.T
    bent = np.stack([x + 25 * np.sin(y / 40), y + 15 * np.cos(x / 50)], axis=1)  # a smooth fold
    assert consistent_matches(points, bent).mean() > 0.95
    scrambled = bent[rng.permutation(len(bent))]
    assert consistent_matches(points, scrambled).mean() < 0.05
    assert not consistent_matches(points[:5], bent[:5]).any()  # too few to judge


def test_chance_matches_clustered_on_both_sides_pass_the_shared_neighbours_but_not_the_affine_test():
    """A textured patch of a whole photo's clutter matched at random into a textured patch
    of a candidate: each match's neighbours are each other's on both sides, so the first
    test keeps many, but they land nowhere near where their neighbours' affine map puts them."""
    rng = np.random.default_rng(0)
    patch, elsewhere = rng.uniform(0, 40, (30, 2)), rng.uniform(0, 40, (30, 2)) + 200
    query = np.concatenate([patch, rng.uniform(0, 600, (150, 2))])
    candidate = np.concatenate([elsewhere, rng.uniform(0, 600, (150, 2))])
    assert shared_neighbours(query, candidate)[:30].sum() >= 12
    assert consistent_matches(query, candidate)[:30].sum() <= 2 and not consistent_matches(query, candidate)[30:].any()
    points = rng.uniform(0, 300, (60, 2))
    assert locally_affine(points, points @ np.array([[0.9, 0.3], [-0.2, 1.1]]) + 40).all()  # an affine map itself passes


def test_the_affine_test_checks_small_sets_against_each_other_and_rejects_the_smallest():
    """The first test can keep a handful of chance matches; at most ``NEIGHBOURS`` of them
    are each fitted with all the others, and fewer than ``MIN_AFFINE_SET`` are no evidence."""
    from dalf_retrieval.rerank.verify import MIN_AFFINE_SET, NEIGHBOURS

    rng = np.random.default_rng(1)
    warp = np.array([[0.9, 0.3], [-0.2, 1.1]])
    for m in range(MIN_AFFINE_SET, NEIGHBOURS + 1):
        points = rng.uniform(0, 300, (m, 2))
        assert locally_affine(points, points @ warp + 40).all(), m
        assert locally_affine(points, rng.uniform(0, 300, (m, 2))).sum() <= 1, m
    few = rng.uniform(0, 300, (MIN_AFFINE_SET - 1, 2))
    assert not locally_affine(few, few + 5).any()


@pytest.fixture(scope="module")
def views(tiny_dataset, extractor):
    """DALF features of every view of the tiny dataset, inside its mask."""
    features = {}
    for entry in scan_images(tiny_dataset):
        image = load_image(entry.path)
        mask = None if entry.mask is None else load_mask(entry.mask, image.shape[:2])
        features[entry.key] = extractor.extract(image, mask=mask)
    return features


def test_verifier_accepts_a_deformed_pair_and_rejects_unrelated_images(views):
    objects = sorted({key.split("/")[0] for key in views if key.endswith("/view01.png")})
    first, other = objects[0], objects[1]
    same = len(verified_matches(views[f"{first}/view00.png"], views[f"{first}/view01.png"]))
    unrelated = len(verified_matches(views[f"{first}/view00.png"], views[f"{other}/view00.png"]))
    assert same >= 20 and unrelated <= same / 5


def decoy_query(true_view: Features, decoys: list[Features], seed: int = 0) -> Features:
    """The true view's features plus every decoy's descriptors at scrambled positions: the
    BoVW histogram then looks like the decoys, but their matches are not consistent."""
    rng = np.random.default_rng(seed)
    height, width = true_view.image_size
    keypoints = [true_view.keypoints] + [rng.uniform(0, [width, height], (len(d), 2)).astype(np.float32) for d in decoys]
    descriptors = [true_view.descriptors] + [d.descriptors for d in decoys]
    scores = np.zeros(sum(len(k) for k in keypoints), np.float32)
    return Features(np.concatenate(keypoints), scores, np.concatenate(descriptors), true_view.image_size)


def test_reranking_lifts_a_true_match_the_shortlist_ranked_low(views, extractor, tiny_dataset, tmp_path):
    entries = scan_images(tiny_dataset)
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(vocab_size=20, sample=1500), extractor)
    database = [e for e in entries if not e.key.endswith("view00.png")]
    engine.add_features(database, views, tiny_dataset)
    target = sorted(e.key for e in database if "/view" in e.key)[0]
    label = target.split("/")[0]
    decoys = [views[e.key] for e in database if e.label != label]
    query = decoy_query(views[f"{label}/view00.png"], decoys)
    plain = [h.path for h in engine.query(query, k=len(database), rerank=0)]
    reranked = engine.query(query, k=len(database))
    assert plain.index(target) >= 2, "the construction should hide the true view from the first stage"
    assert reranked[0].label == label and reranked[0].verified > max(h.verified for h in reranked[1:])


def test_match_command_writes_a_picture(tiny_dataset, tmp_path, weights_path):
    import cv2
    from typer.testing import CliRunner

    from dalf_retrieval.cli import app

    runner = CliRunner()
    first = sorted(tiny_dataset.glob("*/view01.png"))[0]
    out = tmp_path / "m" / "matches.png"
    result = runner.invoke(app, ["match", str(first.with_name("view00.png")), str(first), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["verified"] > 0 and summary["out"] == str(out)
    picture = cv2.imread(str(out))
    from dalf_retrieval.rerank.draw import CAPTION, DIVIDER

    assert picture is not None and picture.shape[:2] == (CAPTION + 150 + CAPTION, 200 + DIVIDER + 200)  # names, divider, count
    missing = runner.invoke(app, ["match", str(tmp_path / "nope.png"), str(first)])
    assert missing.exit_code == 1 and "nope.png" in missing.output and "Traceback" not in missing.output


def test_rerank_argument_and_a_vanished_candidate(views, extractor, tiny_dataset, tmp_path):
    entries = scan_images(tiny_dataset)
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(vocab_size=20, sample=1500), extractor)
    engine.add_features(entries, views, tiny_dataset)
    query = views[entries[1].key]
    with pytest.raises(RetrievalError, match="rerank must be >= 0"):
        engine.query(entries[1].path, rerank=-1)
    for row in engine.parts().store.images():  # a writer removed the files after the search
        if row["path"] != entries[1].key:
            engine.parts().features.remove(row["sha256"])
    hits = engine.query(query, k=3)
    assert hits[0].path == entries[1].key and all(h.verified == 0 for h in hits[1:])


def test_expansion_trusts_only_verified_results():
    ranked = [Scored(i, score, Evidence(np.zeros((count, 2), np.int64), count))
              for i, score, count in [(1, 30.5, 30), (2, 10.2, 10), (3, 25.1, MIN_VERIFIED), (4, 90.0, 90)]]
    assert trusted(ranked) == [1, 3]  # the first EXPANSION_IMAGES, verified enough
    vector = np.array([[1.0, 0.0, 0.0]], np.float32)
    grown = expanded_vector(vector, np.array([[0.0, 1.0, 0.0]], np.float32))
    assert np.allclose(grown, [[2 ** -0.5, 2 ** -0.5, 0.0]])


def test_query_expansion_in_the_engine(views, extractor, tiny_dataset, tmp_path):
    entries = scan_images(tiny_dataset)
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(vocab_size=20, sample=1500), extractor)
    database = [e for e in entries if not e.key.endswith("view00.png")]
    engine.add_features(database, views, tiny_dataset)
    label = sorted(e.label for e in database)[0]
    query = views[f"{label}/view00.png"]
    plain = engine.query(query, k=len(database), rerank=1)
    assert sum(h.verified is not None for h in plain) == 1
    expanded = engine.query(query, k=len(database), rerank=1, expand=True)
    assert expanded[0].label == label and expanded[0].verified >= MIN_VERIFIED
    assert sum(h.verified is not None for h in expanded) > 1  # the expanded search's shortlist was verified too
    assert sorted(h.path for h in expanded) == sorted(h.path for h in plain)  # nothing lost, nothing twice
    rng = np.random.default_rng(1)
    noise = rng.normal(size=(300, 128)).astype(np.float32)
    unrelated = Features(rng.uniform(0, 200, (300, 2)).astype(np.float32), np.zeros(300, np.float32),
                         noise / np.linalg.norm(noise, axis=1, keepdims=True), (150, 200))
    unexpanded = engine.query(unrelated, k=5, rerank=5)
    assert max(h.verified for h in unexpanded) < MIN_VERIFIED  # nothing to trust: no expansion
    assert engine.query(unrelated, k=5, rerank=5, expand=True).hits == unexpanded.hits
    with pytest.raises(RetrievalError, match="expand needs rerank > 0"):
        engine.query(query, rerank=0, expand=True)


def test_match_pictures_have_names_a_divider_and_a_bounded_number_of_lines(tmp_path):
    from dalf_retrieval.rerank.draw import CAPTION, DIVIDER, draw_matches

    a, b = np.full((400, 640, 3), 255, np.uint8), np.full((480, 560, 3), 255, np.uint8)  # white: the divider must show
    rng = np.random.default_rng(0)
    xy_a, xy_b = rng.uniform(10, 390, (300, 2)), rng.uniform(10, 470, (300, 2))
    counts = {}
    for lines in (120, 0):
        draw_matches(a, b, xy_a, xy_b, tmp_path / f"{lines}.png", ("a.png", "b.png"), max_lines=lines)
        picture = cv2.imread(str(tmp_path / f"{lines}.png"))
        assert picture.shape == (CAPTION + 480 + CAPTION, 640 + DIVIDER + 560, 3)
        assert (picture[:CAPTION, 640 + DIVIDER // 2] == 128).all()  # the gray rule runs through the captions
        assert (picture[:CAPTION, :630] < 128).any() and (picture[:CAPTION, 650:] < 128).any()  # a name above each image
        coloured = picture[CAPTION:-CAPTION].astype(int)
        counts[lines] = int(((coloured.max(axis=2) - coloured.min(axis=2)) > 80).sum())
    assert counts[120] < 0.7 * counts[0]  # 120 of the 300 lines drawn
