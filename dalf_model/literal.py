"""The DALF specification followed literally, with none of the extractor's shortcuts.

Unfolded BatchNorm, the default memory layout, the thin-plate spline evaluated for every
keypoint from its own conditioned grid and control points (as the reference
implementation does), and the polar HardNet over all patches in one batch. It is slow on
purpose: ``bench-extract`` times it as the baseline the extractor's speed-up is measured
against, and the tests check the constant-kernel shortcut of ``warper`` against it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .network import DALF, DETECTION_THRESHOLD, detect
from .sampling import sample_at_keypoints
from .warper import CONDITION_OFFSET, CONDITION_SCALE, CONTROL_GRID, PATCH_SIZE, polar_offsets


def literal_patches(gray: torch.Tensor, keypoints: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """N x 1 x 32 x 32 polar patches, the TPS evaluated per keypoint (architecture sec. 4)."""
    height, width = gray.shape[-2:]
    n = len(keypoints)
    centres = keypoints * keypoints.new_tensor([2.0 / width, 2.0 / height]) - 1.0
    absolute = polar_offsets(width, height).view(1, -1, 2) + centres[:, None, :]
    vmin = absolute.min(dim=1, keepdim=True).values
    ptp = absolute.max(dim=1, keepdim=True).values - vmin
    grid = (absolute - vmin) / ptp * CONDITION_SCALE + CONDITION_OFFSET  # N x 1024 x 2
    as_image = grid.view(n, PATCH_SIZE, PATCH_SIZE, 2).permute(0, 3, 1, 2)
    controls = F.interpolate(as_image, size=(CONTROL_GRID, CONTROL_GRID)).flatten(2).transpose(1, 2)
    distance = torch.cdist(grid, controls)  # N x 1024 x 64
    radial = distance.square() * torch.log(distance + 1e-6)
    free = theta[:, : CONTROL_GRID * CONTROL_GRID - 1]
    weights = torch.cat([-free.sum(dim=1, keepdim=True), free], dim=1)  # w_0 = -sum(w_1..w_63)
    affine = torch.cat([torch.ones_like(grid[..., :1]), grid], dim=-1)
    warped = grid + affine @ theta[:, CONTROL_GRID * CONTROL_GRID - 1 :] + radial @ weights
    points = (warped - CONDITION_OFFSET) / CONDITION_SCALE * ptp + vmin
    sampled = F.grid_sample(gray, points.view(1, n, -1, 2), mode="bilinear", padding_mode="zeros", align_corners=False)
    return sampled.view(n, 1, PATCH_SIZE, PATCH_SIZE)


@torch.inference_mode()
def literal_extract(
    network: DALF, gray: torch.Tensor, top_k: int = 1024, threshold: float = DETECTION_THRESHOLD
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints (N x 2) and descriptors (N x 128) of a 1 x 1 x H x W image, literally."""
    dense = network.dense(gray)
    keypoints, _ = detect(dense.heatmap[0, 0], top_k, threshold)
    size = gray.shape[-2:]
    distinct = sample_at_keypoints(dense.features, keypoints, size, mode="bicubic")
    theta = network.tps_net.theta(sample_at_keypoints(dense.tps_features, keypoints, size, mode="bilinear"))
    invariant = network.hardnet(literal_patches(gray, keypoints, theta))
    return keypoints, network.fusion_layer(invariant, distinct)
