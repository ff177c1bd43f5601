"""The TPS warper: predicts a thin-plate-spline deformation per keypoint and samples a
32 x 32 polar patch (rows = angle, columns = radius) through it.

The conditioned polar grid is identical for every keypoint and image size, so the TPS
kernel matrix is a constant computed once (``docs/dalf_architecture.md`` section 4).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

PATCH_SIZE = 32
CONTROL_GRID = 8
MAX_RADIUS = 32
N_TPS_PARAMS = CONTROL_GRID * CONTROL_GRID + 2  # 63 free weights + 3 affine rows
CONDITION_SCALE, CONDITION_OFFSET = 0.3, 0.35


def polar_offsets(width: int, height: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Polar sample offsets around a keypoint in normalised units, 32 x 32 x 2 (x, y)."""
    n = PATCH_SIZE
    u = (2 * torch.arange(n, dtype=dtype) + 1) / n - 1
    s = (u + 1) / 2  # radius fraction per column
    t = (u + 1) * math.pi  # angle per row
    r = (1 + s * (n - 1) - 1) / (n - 1) * 2 * MAX_RADIUS / width
    ox = r[None, :] * torch.cos(t)[:, None]
    oy = r[None, :] * torch.sin(t)[:, None] * (width / height)
    return torch.stack([ox, oy], dim=-1)


def conditioned_grid() -> torch.Tensor:
    """The polar grid after min/max conditioning: the same for every keypoint, 32 x 32 x 2."""
    offsets = polar_offsets(PATCH_SIZE, PATCH_SIZE, dtype=torch.float64)
    flat = offsets.view(-1, 2)
    vmin, vmax = flat.min(0).values, flat.max(0).values
    return (offsets - vmin) / (vmax - vmin) * CONDITION_SCALE + CONDITION_OFFSET


def tps_kernel_matrix(grid: torch.Tensor) -> torch.Tensor:
    """Map TPS parameters (66 x 2) to displacements at every grid point: ``z = K @ theta``.

    Control points are the 8 x 8 nearest-neighbour downsample of ``grid``. The reduced
    parameterisation sets ``w_0 = -sum(w_1..w_63)``, so column k-1 holds ``U_k - U_0``;
    the last three columns are the affine part ``[1, qx, qy]``.
    """
    points = grid.reshape(-1, 2)
    controls = F.interpolate(grid.permute(2, 0, 1)[None], size=(CONTROL_GRID, CONTROL_GRID))
    controls = controls[0].reshape(2, -1).t()
    d = torch.cdist(points, controls)
    u = d.square() * torch.log(d + 1e-6)
    radial = u[:, 1:] - u[:, :1]
    affine = torch.cat([torch.ones_like(points[:, :1]), points], dim=1)
    return torch.cat([radial, affine], dim=1)


class TPSWarper(nn.Module):
    """``fcn`` maps dense features to TPS parameter features, ``attn`` regresses theta."""

    def __init__(self, in_channels: int = 64, hidden: int = 128) -> None:
        super().__init__()
        self.fcn = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden, affine=False),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=0, bias=False),
            nn.BatchNorm2d(hidden, affine=False),
            nn.ReLU(inplace=True),
        )
        self.attn = nn.Sequential(
            nn.Linear(hidden, 256),
            nn.BatchNorm1d(256, affine=False),
            nn.ReLU(inplace=True),
            nn.Dropout(0.1),
            nn.Linear(256, 256),
            nn.ReLU(inplace=True),
            nn.Dropout(0.1),
            nn.Linear(256, N_TPS_PARAMS * 2),
            nn.Tanh(),
        )
        grid = conditioned_grid()
        self.register_buffer("grid", grid.float().reshape(-1, 2), persistent=False)
        self.register_buffer("kernel", tps_kernel_matrix(grid).float(), persistent=False)

    def theta(self, param_features: torch.Tensor) -> torch.Tensor:
        """N x 128 sampled parameter features -> N x 66 x 2 TPS parameters."""
        return self.attn(param_features).view(-1, N_TPS_PARAMS, 2)

    def _displacements(self, theta: torch.Tensor) -> torch.Tensor:
        """``kernel @ theta`` for N x 66 x 2 ``theta``: N x 1024 x 2, as one (1024 x 66) @
        (66 x 2N) product; broadcasting the kernel ran N products of two columns each, about
        half of the patch sampling's time."""
        count = len(theta)
        columns = theta.permute(1, 0, 2).reshape(N_TPS_PARAMS, 2 * count)
        return (self.kernel @ columns).view(-1, count, 2).transpose(0, 1).contiguous()

    def sample_patches(
        self, gray: torch.Tensor, keypoints: torch.Tensor, theta: torch.Tensor
    ) -> torch.Tensor:
        """Sample N x 1 x 32 x 32 warped polar patches from the 1 x 1 x H x W image."""
        height, width = gray.shape[-2:]
        centres = keypoints * keypoints.new_tensor([2.0 / width, 2.0 / height]) - 1.0
        polar = polar_offsets(width, height).to(keypoints.device).view(-1, 2)
        # Adding a centre is monotonic in floating point, so the extremes of a patch's points
        # are the polar grid's extremes plus its centre, to the bit: no N x 1024 x 2 sums.
        vmin = (polar.min(0).values + centres)[:, None, :]
        ptp = (polar.max(0).values + centres)[:, None, :] - vmin
        warped = self.grid + self._displacements(theta.float())
        points = (warped - CONDITION_OFFSET) / CONDITION_SCALE * ptp + vmin
        grid = points.view(1, -1, PATCH_SIZE * PATCH_SIZE, 2).to(gray.dtype)
        patches = F.grid_sample(gray, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return patches.view(-1, 1, PATCH_SIZE, PATCH_SIZE)
