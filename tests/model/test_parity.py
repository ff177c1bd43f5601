"""The extractor against the reference implementation's stored outputs, with the
tolerances of ``parity_checks`` that hold on any CPU, thread count and kernel ISA."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import parity_checks as checks
from conftest import REFERENCE_DIR, require
from dalf_model import DALF, DALFExtractor, warper
from dalf_model.image_io import to_gray_tensor
from dalf_model.literal import literal_extract
from dalf_model.weights import load_state

REFERENCES = ["astronaut_301x419", "bag_frame100", "kanagawa_1", "kanagawa_2"]
ONE_REFERENCE = "astronaut_301x419"  # for the checks that do not depend on the image (and the broken networks)


@pytest.fixture(scope="module", params=REFERENCES)
def reference(request):
    return dict(np.load(require(REFERENCE_DIR / f"{request.param}.npz")))


@pytest.fixture(scope="module")
def one_reference():
    return dict(np.load(require(REFERENCE_DIR / f"{ONE_REFERENCE}.npz")))


@torch.inference_mode()
def test_heatmap_matches(extractor, reference):
    heatmap = extractor.inference_network.dense(to_gray_tensor(reference["image"])).heatmap[0, 0].numpy()
    checks.check_heatmap(heatmap, reference)


def test_keypoints_scores_descriptors_match(extractor, reference):
    checks.check_extraction(extractor, reference)


def test_polar_patches_and_descriptor_halves_match(extractor, reference):
    checks.check_described_at_reference_keypoints(extractor, reference)


def test_fast_mode_stays_close(fast_extractor, extractor, one_reference):
    """bfloat16 HardNet: float32's keypoints (the backbone is float32 in both modes: the
    same heat map to the bit in one process), descriptors at cosine > 0.995, through
    ``extract`` and at the reference's keypoints. On 128 keypoints of one image: bfloat16
    computes nothing that depends on the image's content or on the keypoints' count, and
    without native kernels (AVX2) 1,024 patches take it 20 s."""
    exact, fast = extractor.extract(one_reference["image"], top_k=128), fast_extractor.extract(one_reference["image"], top_k=128)
    assert np.array_equal(fast.keypoints, exact.keypoints) and np.array_equal(fast.scores, exact.scores)
    assert checks.min_cosine(fast.descriptors, exact.descriptors) > 0.995
    checks.check_described_at_reference_keypoints(fast_extractor, one_reference, min_cos=0.995, part_tol=0.1, rows=128)


# --- A broken network must fail the checks above --------------------------------------

def loaded_network(weights_path) -> DALF:
    network = DALF()
    load_state(network, weights_path)
    return network.eval()


def perturb_weights(module: torch.nn.Module, relative: float) -> None:
    torch.manual_seed(0)
    module.weight.data *= 1 + relative * torch.randn_like(module.weight)


def break_decoder_weights(network: DALF) -> None:
    perturb_weights(network.net.decoder.convs[1].conv[3], 1e-3)


def break_hardnet_weights(network: DALF) -> None:
    perturb_weights(network.hardnet.features[6], 1e-2)


def break_batchnorm_eps(network: DALF) -> None:
    network.net.encoder.blocks[0].convs[1].eps = 1e-3


def break_circular_padding(network: DALF) -> None:
    network.hardnet.features[1] = torch.nn.ZeroPad2d((0, 0, 1, 1))


def break_heatmap_padding(network: DALF) -> None:
    network.net.decoder.conv_heatmap[0].padding_mode = "replicate"


@pytest.mark.parametrize(
    "breakage",
    [break_decoder_weights, break_hardnet_weights, break_batchnorm_eps, break_circular_padding, break_heatmap_padding],
)
def test_broken_network_fails(weights_path, one_reference, breakage):
    network = loaded_network(weights_path)
    breakage(network)
    with pytest.raises(AssertionError):
        checks.check_all(DALFExtractor(network), one_reference)


RIGHT_POLAR_OFFSETS = warper.polar_offsets


def polar_offsets_rotated_one_step(width, height, dtype=torch.float32):
    return torch.roll(RIGHT_POLAR_OFFSETS(width, height, dtype), 1, dims=0)


def polar_offsets_normalised_by_size_minus_one(width, height, dtype=torch.float32):
    return RIGHT_POLAR_OFFSETS(width - 1, height - 1, dtype)


@pytest.mark.parametrize("wrong_grid", [polar_offsets_rotated_one_step, polar_offsets_normalised_by_size_minus_one])
def test_wrong_polar_grid_fails(weights_path, one_reference, wrong_grid, monkeypatch):
    monkeypatch.setattr(warper, "polar_offsets", wrong_grid)
    with pytest.raises(AssertionError):
        checks.check_all(DALFExtractor(loaded_network(weights_path)), one_reference)


@pytest.mark.parametrize("window, threshold", [(5, 25.0), (3, 20.0)], ids=["5x5-suppression", "low-threshold"])
def test_wrong_detection_fails(one_reference, window, threshold):
    """The keypoint check on its own, fed the reference heat map through a wrong detector."""
    heatmap = torch.from_numpy(one_reference["heatmap"])
    peaks = F.max_pool2d(heatmap[None, None], window, stride=1, padding=window // 2)[0, 0]
    ys, xs = torch.nonzero((heatmap == peaks) & (heatmap > threshold), as_tuple=True)
    order = torch.argsort(heatmap[ys, xs], descending=True)[: int(one_reference["top_k"])]
    keypoints = torch.stack([xs[order], ys[order]], dim=1).float().numpy()
    with pytest.raises(AssertionError):
        checks.check_keypoints(keypoints, heatmap[ys[order], xs[order]].numpy(), one_reference)


def test_reference_detection_passes(one_reference):
    """The same keypoint check accepts the reference's own keypoints (it is not vacuous)."""
    xy = one_reference["xy"].astype(np.float32)
    checks.check_keypoints(xy, one_reference["score"], one_reference)


def test_literal_specification_matches_reference(extractor, one_reference):
    """The slow, literal path (bench-extract's baseline) computes the same network."""
    keypoints, descriptors = literal_extract(extractor.network, to_gray_tensor(one_reference["image"]))
    scores = one_reference["heatmap"][keypoints[:, 1].long(), keypoints[:, 0].long()]
    checks.check_keypoints(keypoints.numpy(), scores, one_reference)
    ours, refs = checks.shared_rows(keypoints.numpy(), one_reference)
    assert checks.min_cosine(descriptors.numpy()[ours], one_reference["desc"][refs]) > checks.DESCRIPTOR_MIN_COSINE
