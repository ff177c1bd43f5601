"""Descriptor heads: the rotation-invariant polar HardNet and the fusion layer that mixes
its output with the distinct (backbone) descriptor (``docs/dalf_architecture.md`` 5-6)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .features import DESCRIPTOR_DIM  # noqa: F401  (re-exported)

HALF_DIM = 64


def polar_conv_unit(c_in: int, c_out: int, stride: int = 1) -> list[nn.Module]:
    """Circular padding along the angle rows, zero padding along the radius columns."""
    return [
        nn.CircularPad2d((0, 0, 1, 1)),
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=(0, 1), bias=False),
        nn.BatchNorm2d(c_out, affine=False),
        nn.ReLU(inplace=True),
    ]


def radial_conv_unit(c: int, width: int, relu: bool = True) -> list[nn.Module]:
    """A 1 x width convolution along the radius after the angle axis is pooled away."""
    layers: list[nn.Module] = [nn.Conv2d(c, c, (1, width), bias=False), nn.BatchNorm2d(c, affine=False)]
    return layers + [nn.ReLU(inplace=True)] if relu else layers


class PolarHardNet(nn.Module):
    """32 x 32 polar patches (N x 1 x 32 x 32) -> N x 64 rotation-invariant descriptors."""

    def __init__(self) -> None:
        super().__init__()
        c = HALF_DIM
        self.features = nn.Sequential(
            nn.InstanceNorm2d(1, affine=False),
            *polar_conv_unit(1, 32),
            *polar_conv_unit(32, 32),
            *polar_conv_unit(32, c, stride=2),
            *polar_conv_unit(c, c),
            *polar_conv_unit(c, c, stride=2),
            *polar_conv_unit(c, c),
            nn.Dropout(0.1),
            nn.AvgPool2d((8, 1), stride=1),
            *radial_conv_unit(c, 3),
            *radial_conv_unit(c, 3),
            *radial_conv_unit(c, 3),
            *radial_conv_unit(c, 2, relu=False),
        )

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.features(patches).flatten(1)


class FusionLayer(nn.Sequential):
    """Gates the concatenated [invariant, distinct] descriptor and L2-normalises it."""

    def __init__(self) -> None:
        d = DESCRIPTOR_DIM
        super().__init__(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d), nn.Sigmoid())

    def forward(self, invariant: torch.Tensor, distinct: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        joint = torch.cat([invariant, distinct], dim=1)
        return F.normalize(super().forward(joint) * joint, dim=1)
