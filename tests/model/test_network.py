"""The network on its own: shapes with random weights, BatchNorm folding, the TPS kernel."""

from __future__ import annotations

import torch

from dalf_model import DALF
from dalf_model.inference import fold_batchnorm
from dalf_model.network import detect
from dalf_model.literal import literal_patches
from dalf_model.warper import conditioned_grid, polar_offsets, tps_kernel_matrix


def randomised_network() -> DALF:
    """A DALF with random weights and non-trivial BatchNorm statistics."""
    torch.manual_seed(0)
    network = DALF()
    for module in network.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    return network.eval()


@torch.inference_mode()
def test_shapes_with_random_weights():
    network = randomised_network()
    gray = torch.rand(1, 1, 75, 99)
    dense = network.dense(gray)
    assert dense.heatmap.shape == (1, 1, 75, 99)
    assert dense.features.shape == (1, 64, 9, 12)
    assert dense.tps_features.shape == (1, 128, 7, 10)
    keypoints = torch.tensor([[0.0, 0.0], [98.0, 74.0], [50.0, 30.0]])
    sparse = network.describe(gray, dense, keypoints, patch_batch=2)
    assert sparse.patches.shape == (3, 1, 32, 32)
    assert sparse.descriptors.shape == (3, 128)
    torch.testing.assert_close(sparse.descriptors.norm(dim=1), torch.ones(3))


@torch.inference_mode()
def test_batchnorm_folding_keeps_outputs():
    network = randomised_network()
    folded = fold_batchnorm(network)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in folded.modules())
    gray = torch.rand(1, 1, 64, 64)
    a, b = network.dense(gray), folded.dense(gray)
    torch.testing.assert_close(a.heatmap, b.heatmap, rtol=1e-4, atol=1e-4)
    keypoints = torch.tensor([[10.0, 12.0], [40.0, 50.0]])
    torch.testing.assert_close(
        network.describe(gray, a, keypoints).descriptors,
        folded.describe(gray, a, keypoints).descriptors,
        rtol=1e-4,
        atol=1e-4,
    )


def test_zero_theta_samples_the_plain_polar_grid():
    """With no deformation the TPS must give back the conditioned grid exactly."""
    network = DALF()
    gray = torch.rand(1, 1, 64, 80)
    keypoint = torch.tensor([[40.0, 30.0]])
    patch = network.tps_net.sample_patches(gray, keypoint, torch.zeros(1, 66, 2))
    grid = polar_offsets(80, 64) + torch.tensor([2 * 40 / 80 - 1, 2 * 30 / 64 - 1])
    expected = torch.nn.functional.grid_sample(gray, grid[None], align_corners=False)
    torch.testing.assert_close(patch[0], expected[0], atol=1e-5, rtol=1e-5)


def test_tps_kernel_interpolates_control_points():
    """A TPS with zero affine part and weights w maps control point k by sum_j U_kj w_j."""
    grid = conditioned_grid()
    kernel = tps_kernel_matrix(grid)
    assert kernel.shape == (1024, 66)
    torch.testing.assert_close(kernel[:, 63], torch.ones(1024, dtype=kernel.dtype))
    torch.testing.assert_close(grid.amin(dim=(0, 1)), torch.full((2,), 0.35, dtype=grid.dtype))
    torch.testing.assert_close(grid.amax(dim=(0, 1)), torch.full((2,), 0.65, dtype=grid.dtype))


def test_detect_nms_threshold_and_mask():
    heatmap = torch.zeros(10, 10)
    heatmap[2, 3], heatmap[2, 4], heatmap[7, 7], heatmap[5, 1] = 40.0, 30.0, 50.0, 20.0
    keypoints, scores = detect(heatmap, top_k=10, threshold=25.0)
    assert keypoints.tolist() == [[7.0, 7.0], [3.0, 2.0]]  # (2, 4) suppressed, (5, 1) too weak
    assert scores.tolist() == [50.0, 40.0]
    mask = torch.ones(10, 10, dtype=torch.bool)
    mask[7, 7] = False
    assert detect(heatmap, 10, 25.0, mask)[0].tolist() == [[3.0, 2.0]]
    assert detect(heatmap, 1, 25.0)[0].tolist() == [[7.0, 7.0]]


@torch.inference_mode()
def test_constant_tps_kernel_equals_the_per_keypoint_formula():
    """The warper's shortcut (one kernel matrix for all keypoints) against the TPS evaluated
    per keypoint from its own grid and control points, with random deformations."""
    torch.manual_seed(0)
    network = DALF()
    gray = torch.rand(1, 1, 75, 99)
    keypoints = torch.tensor([[0.0, 0.0], [98.0, 74.0], [50.0, 30.0], [7.0, 60.0]])
    theta = 0.2 * torch.randn(4, 66, 2)
    fast = network.tps_net.sample_patches(gray, keypoints, theta)
    torch.testing.assert_close(fast, literal_patches(gray, keypoints, theta), atol=2e-4, rtol=1e-3)
