"""The training's validation figure: MS and MMA at 3 px on fixed synthetic pairs."""

from __future__ import annotations

import numpy as np
import pytest

from dalf_model import Features
from dalf_model.train.pairs import Perturbations, make_pair
from dalf_model.train.validation import evaluate, mutual_nearest, paired_change, pair_counts, validation_pairs

from conftest import SHARED, require


def _features(xy: np.ndarray, descriptors: np.ndarray) -> Features:
    return Features(xy.astype(np.float32), np.ones(len(xy), np.float32), descriptors.astype(np.float32), (64, 64))


def test_counts_on_hand_made_matches():
    source = np.random.default_rng(0).random((96, 96)).astype(np.float32)
    pair = make_pair(source, (64, 64), 1.0, np.random.default_rng(1), Perturbations(photometric=False))
    rows, columns = np.nonzero(pair.valid[16:48, 16:48])
    pick = np.random.default_rng(2).choice(len(rows), 12, replace=False)
    xy_a = np.stack([columns[pick] + 16, rows[pick] + 16], axis=1)
    xy_b = xy_a + pair.flow[xy_a[:, 1], xy_a[:, 0]]
    codes = np.eye(12)
    assert pair_counts(_features(xy_a, codes), _features(xy_b, codes), pair) == (12, 12, 12)
    swapped = codes[np.roll(np.arange(12), 1)]  # every match pairs a keypoint with another's correspondent
    assert pair_counts(_features(xy_a, codes), _features(xy_b, swapped), pair)[:2] == (0, 12)
    outside = np.argwhere(~pair.valid)[:1, ::-1]  # (x, y) of a pixel of A that lands outside B
    assert len(outside) == 1
    with_outside = _features(np.concatenate([xy_a, outside]), np.eye(13)[:, :12])
    assert pair_counts(with_outside, _features(xy_b, codes), pair) == (12, 12, 12)  # it cannot count against MS


def test_mutual_nearest_keeps_only_mutual_pairs():
    a = np.array([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]])
    b = np.array([[1.0, 0.0], [0.0, 1.0]])
    index_a, index_b = mutual_nearest(a, b)
    assert index_a.tolist() == [0, 2] and index_b.tolist() == [0, 1]
    assert [len(i) for i in mutual_nearest(a[:0], b)] == [0, 0]


def test_the_released_weights_match_most_validation_pairs(extractor, tmp_path):
    photo = require(SHARED / "data" / "real" / "kanagawa_1.png")
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / photo.name).write_bytes(photo.read_bytes())
    pairs = validation_pairs(tmp_path / "photos", count=3, size=(128, 128))
    again = validation_pairs(tmp_path / "photos", count=3, size=(128, 128))
    assert all(np.array_equal(p.b, q.b) for p, q in zip(pairs, again))  # fixed: checkpoints compare
    figures = evaluate(extractor.extract, pairs)
    assert figures.pairs == 3 and figures.matches > 50
    assert figures.mean_matching_accuracy > 0.5 and 0.2 < figures.matching_score <= figures.mean_matching_accuracy

    def shuffled(image: np.ndarray) -> Features:
        found = extractor.extract(image)
        order = np.random.default_rng(0).permutation(len(found))
        return Features(found.keypoints, found.scores, found.descriptors[order], found.image_size)

    assert evaluate(shuffled, pairs).mean_matching_accuracy < 0.1


def test_validate_command(weights_path, tmp_path):
    import json

    from typer.testing import CliRunner

    from dalf_retrieval.cli import app

    photo = require(SHARED / "data" / "real" / "kanagawa_2.png")
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / photo.name).write_bytes(photo.read_bytes())
    runner = CliRunner()
    result = runner.invoke(app, ["validate", str(tmp_path / "photos"), "--pairs", "2", "--size", "96", "--json",
                                 "--weights", str(weights_path)])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output)
    assert figures["pairs"] == 2 and 0 < figures["mean_matching_accuracy"] <= 1 and 0 <= figures["matching_score"] <= 1
    same = runner.invoke(app, ["validate", str(tmp_path / "photos"), "--pairs", "2", "--size", "96", "--against", "released"])
    assert same.exit_code == 0, same.output  # the released weights against themselves: no change at all
    assert "against released: MS " in same.output and "(+0.000 +- 0.000 over the pairs)" in same.output
    empty = runner.invoke(app, ["validate", str(tmp_path / "nothing")])
    assert empty.exit_code == 1 and "nothing: not a folder of training images" in empty.output


def test_paired_change_is_the_mean_change_with_its_standard_error():
    change, error = paired_change([0.5, 0.6, 0.7, 0.4], [0.6, 0.6, 0.9, 0.5])
    assert change == pytest.approx(0.1) and error == pytest.approx(np.std([0.1, 0.0, 0.2, 0.1], ddof=1) / 2)
    with pytest.raises(ValueError, match="same pairs"):
        paired_change([0.5], [0.5, 0.6])
