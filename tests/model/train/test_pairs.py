"""The synthetic training-pair generator (issue #12): exact flow, validity, curriculum,
determinism, batch layout and clear errors. Tiny images; runs in seconds on a CPU."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dalf_model.errors import DALFError
from dalf_model.train.pairs import (
    PairBatch,
    Perturbations,
    SyntheticPairs,
    TrainingDataError,
    difficulty_at,
    make_pair,
    random_warp,
)

SIZE = (48, 64)  # (height, width) of the crops
GEOMETRY_ONLY = Perturbations(photometric=False)


def smooth_image(shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    """Textured but smooth (bilinear interpolation is accurate on it), in [0, 1]."""
    noise = np.random.default_rng(seed).random(shape).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), 2.0)
    return (blurred - blurred.min()) / (blurred.max() - blurred.min())


def sample(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``image`` read at every pixel + flow (bilinear)."""
    ys, xs = np.mgrid[0 : flow.shape[0], 0 : flow.shape[1]].astype(np.float32)
    return cv2.remap(image, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR)


@pytest.fixture
def photo_folder(tmp_path: Path) -> Path:
    """Three RGB photos, one in a subfolder, plus a mask file that is not a photo."""
    (tmp_path / "sub").mkdir()
    for i, name in enumerate(["a.png", "b.JPG", "sub/c.png"]):
        rgb = (smooth_image((80, 100, 3), seed=i) * 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / name), rgb)
    cv2.imwrite(str(tmp_path / "a.mask.png"), np.zeros((80, 100), np.uint8))
    return tmp_path


@pytest.mark.parametrize("seed", range(6))
def test_b_at_a_plus_flow_reproduces_a(seed: int) -> None:
    source = smooth_image((96, 96), seed=seed)
    pair = make_pair(source, SIZE, 1.0, np.random.default_rng(seed), GEOMETRY_ONLY)
    valid = pair.valid
    assert valid.mean() > 0.3
    error = np.abs(sample(pair.b, pair.flow) - pair.a)[valid].mean()
    assert error < 0.01
    # the check has teeth: ignoring the warp is far off
    assert np.abs(pair.b - pair.a)[valid].mean() > 5 * error


@pytest.mark.parametrize("seed", range(4))
def test_flow_inverts_the_backward_map(seed: int) -> None:
    warp = random_warp(SIZE, 1.0, np.random.default_rng(seed), GEOMETRY_ONLY)
    map_x, map_y = warp.backward_map()
    flow, valid = warp.forward_flow()
    ys, xs = np.mgrid[0 : SIZE[0], 0 : SIZE[1]].astype(np.float32)
    back_x, back_y = sample(map_x, flow), sample(map_y, flow)
    # G(F(p)) = p, up to bilinear interpolation of the smooth backward map
    assert np.abs(back_x - xs)[valid].max() < 0.05
    assert np.abs(back_y - ys)[valid].max() < 0.05


def test_difficulty_zero_is_the_identity() -> None:
    source = smooth_image((96, 96))
    pair = make_pair(source, SIZE, 0.0, np.random.default_rng(0))
    assert pair.valid.all()
    np.testing.assert_allclose(pair.flow, 0.0, atol=1e-6)
    np.testing.assert_allclose(pair.b, pair.a, atol=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_valid_pixels_land_inside_b(seed: int) -> None:
    pair = make_pair(smooth_image((96, 96), seed), SIZE, 1.0, np.random.default_rng(seed))
    ys, xs = np.mgrid[0 : SIZE[0], 0 : SIZE[1]]
    x, y = (xs + pair.flow[..., 0])[pair.valid], (ys + pair.flow[..., 1])[pair.valid]
    assert x.min() >= -1e-3 and x.max() <= SIZE[1] - 1 + 1e-3
    assert y.min() >= -1e-3 and y.max() <= SIZE[0] - 1 + 1e-3
    assert np.all(pair.flow[~pair.valid] == 0)
    assert np.isfinite(pair.flow).all()


def test_difficulty_scales_geometry_and_photometry() -> None:
    source = smooth_image((96, 96))

    def mean_flow(difficulty: float) -> float:
        return float(np.abs(make_pair(source, SIZE, difficulty, np.random.default_rng(3)).flow).mean())

    assert 0 < mean_flow(0.3) < mean_flow(1.0)
    still = Perturbations(rotation_deg=0, log_scale=0, perspective=0, translation=0, tps_displacement=0)

    def change(difficulty: float) -> float:
        pair = make_pair(source, SIZE, difficulty, np.random.default_rng(3), still)
        return float(np.abs(pair.b - pair.a).mean())

    assert 0 < change(0.3) < change(1.0)


def test_difficulty_ramps_to_one_at_sixty_percent_then_stays() -> None:
    assert difficulty_at(0, 1000) == 0.0
    assert difficulty_at(300, 1000) == pytest.approx(0.5)
    assert difficulty_at(600, 1000) == 1.0
    assert difficulty_at(800, 1000) == difficulty_at(1000, 1000) == difficulty_at(5000, 1000) == 1.0
    ramp = [difficulty_at(step, 1000) for step in range(0, 1001, 10)]
    assert ramp == sorted(ramp)
    assert difficulty_at(0, 1000, start=0.2) == pytest.approx(0.2)
    assert difficulty_at(600, 1000, start=0.2) == 1.0


def test_batches_have_the_network_layout(photo_folder: Path) -> None:
    pairs = SyntheticPairs(photo_folder, total_steps=4, size=SIZE, batch_size=3)
    assert len(pairs.sources) == 3  # recursive, case-insensitive, mask skipped
    batch = pairs.batch(2)
    assert isinstance(batch, PairBatch)
    assert batch.a.shape == batch.b.shape == (3, 1, *SIZE)
    assert batch.flow.shape == (3, *SIZE, 2) and batch.valid.shape == (3, *SIZE)
    assert batch.a.dtype == batch.b.dtype == batch.flow.dtype == torch.float32
    assert batch.valid.dtype == torch.bool
    assert 0 <= float(batch.a.min()) and float(batch.a.max()) <= 1
    assert 0 <= float(batch.b.min()) and float(batch.b.max()) <= 1


def test_same_seed_same_batches_and_resume(photo_folder: Path) -> None:
    first = SyntheticPairs(photo_folder, total_steps=4, size=SIZE, batch_size=2, seed=7)
    again = SyntheticPairs(photo_folder, total_steps=4, size=SIZE, batch_size=2, seed=7)
    other = SyntheticPairs(photo_folder, total_steps=4, size=SIZE, batch_size=2, seed=8)
    for x, y in zip(first.batch(3), again.batch(3)):
        assert torch.equal(x, y)
    assert not torch.equal(first.batch(3).b, other.batch(3).b)
    resumed = SyntheticPairs(photo_folder, total_steps=4, size=SIZE, batch_size=2, seed=7, start_step=2)
    assert len(resumed) == 2
    for expected, got in zip([first.batch(2), first.batch(3)], resumed):
        for x, y in zip(expected, got):
            assert torch.equal(x, y)


def test_dataloader_workers_keep_step_order(photo_folder: Path) -> None:
    pairs = SyntheticPairs(photo_folder, total_steps=4, size=SIZE, batch_size=1, seed=1)
    loader = torch.utils.data.DataLoader(pairs, batch_size=None, num_workers=2)
    for step, batch in enumerate(loader):
        assert torch.equal(batch.b, pairs.batch(step).b)


def one_line_error(folder: Path) -> str:
    with pytest.raises(TrainingDataError) as caught:
        SyntheticPairs(folder, total_steps=1)
    message = str(caught.value)
    assert isinstance(caught.value, DALFError)
    assert str(folder) in message and "\n" not in message
    return message


def test_empty_folder_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no photos here")
    cv2.imwrite(str(tmp_path / "x.mask.png"), np.zeros((40, 40), np.uint8))
    assert "no images" in one_line_error(tmp_path)


def test_missing_folder_is_one_clear_error(tmp_path: Path) -> None:
    assert "not a folder" in one_line_error(tmp_path / "absent")


def test_unreadable_folder_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    (tmp_path / "empty.png").write_bytes(b"")
    cv2.imwrite(str(tmp_path / "tiny.png"), np.zeros((8, 8), np.uint8))  # under the network's minimum
    assert "could be read" in one_line_error(tmp_path)


def test_unreadable_files_are_skipped_with_a_warning(photo_folder: Path, caplog: pytest.LogCaptureFixture) -> None:
    (photo_folder / "broken.jpg").write_bytes(b"not a jpeg")
    with caplog.at_level(logging.WARNING):
        pairs = SyntheticPairs(photo_folder, total_steps=1, size=SIZE)
    assert len(pairs.sources) == 3
    assert "broken.jpg" in caplog.text

