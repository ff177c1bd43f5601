"""Reading dense maps at sparse keypoints (``docs/dalf_architecture.md`` section 3)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sample_at_keypoints(
    dense: torch.Tensor, keypoints: torch.Tensor, image_size: tuple[int, int], mode: str
) -> torch.Tensor:
    """Interpolate a ``C x h x w`` map (batch of one) at pixel keypoints of the full image.

    Coordinates are normalised by the *full* image size with ``align_corners=True``, even
    though ``dense`` is smaller: that is how the checkpoint was trained.

    Args:
        dense: 1 x C x h x w map.
        keypoints: N x 2 pixel (x, y) in the full image.
        image_size: (H, W) of the full image.
        mode: "bilinear" or "bicubic".

    Returns:
        N x C features.
    """
    height, width = image_size
    scale = keypoints.new_tensor([2.0 / (width - 1), 2.0 / (height - 1)])
    grid = (keypoints * scale - 1.0).view(1, 1, -1, 2).to(dense.dtype)
    sampled = F.grid_sample(dense, grid, mode=mode, align_corners=True)
    return sampled[0, :, 0, :].t()
