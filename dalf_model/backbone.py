"""The DALF backbone: a small U-Net giving a full-resolution keypoint heat map and
coarse (1/8 resolution) dense features.

Layer names follow the released checkpoint (`net.encoder`, `net.decoder`, `net.features`),
so its state dict loads without renaming. See ``docs/dalf_architecture.md`` section 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

ENCODER_CHANNELS = (1, 32, 64, 64)
DECODER_CHANNELS = (64, 64, 32, 1)
FEATURE_CHANNELS = 64


def conv_bn_relu_x2(c_in: int, c_out: int, padding: int) -> list[nn.Module]:
    """Two Conv3x3 -> BatchNorm -> ReLU units (indices 0/1 and 3/4 as in the checkpoint)."""
    return [
        nn.Conv2d(c_in, c_out, 3, padding=padding, bias=False),
        nn.BatchNorm2d(c_out, affine=False),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=padding, bias=False),
        nn.BatchNorm2d(c_out, affine=False),
        nn.ReLU(inplace=True),
    ]


class DownBlock(nn.Module):
    """Two padded conv units followed by a 2x2 max-pool."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(*conv_bn_relu_x2(c_in, c_out, padding=1), nn.MaxPool2d(2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)


class Encoder(nn.Module):
    """Instance-normalised grayscale in, three down blocks out (1/2, 1/4, 1/8)."""

    def __init__(self) -> None:
        super().__init__()
        self.norm = nn.InstanceNorm2d(1, affine=False)
        c = ENCODER_CHANNELS
        self.blocks = nn.ModuleList(DownBlock(c[i], c[i + 1]) for i in range(3))

    def forward(self, gray: torch.Tensor) -> list[torch.Tensor]:
        x = self.norm(gray)
        skips = []
        for block in self.blocks:
            x = block(x)
            skips.append(x)
        return skips


class UpBlock(nn.Module):
    """Two unpadded conv units applied after upsampling and concatenating a skip."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(*conv_bn_relu_x2(c_in, c_out, padding=0))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
        return self.conv(torch.cat([x, skip], dim=1))


class Decoder(nn.Module):
    """Upsamples the 1/8 code back to full resolution and predicts heat-map logits."""

    def __init__(self) -> None:
        super().__init__()
        e, d = ENCODER_CHANNELS, DECODER_CHANNELS
        self.convs = nn.ModuleList(
            [UpBlock(d[0] + e[2], d[1]), UpBlock(d[1] + e[1], d[2])]
        )
        self.conv_heatmap = nn.Sequential(
            nn.Conv2d(d[2], d[2], 3, padding=1, bias=False),
            nn.BatchNorm2d(d[2], affine=False),
            nn.ReLU(inplace=True),
            nn.Conv2d(d[2], 1, 1, bias=True),
        )

    def forward(self, skips: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        e1, e2, e3 = skips
        x = self.convs[0](e3, e2)
        x = self.convs[1](x, e1)
        x = F.interpolate(x, size=size, mode="bicubic", align_corners=True)
        return self.conv_heatmap(x)


class UNet(nn.Module):
    """Heat-map logits ``M`` (B x 1 x H x W) and dense features ``F`` (B x 64 x H/8 x W/8)."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = Encoder()
        self.decoder = Decoder()
        c = FEATURE_CHANNELS
        self.features = nn.Sequential(
            nn.Conv2d(ENCODER_CHANNELS[-1], c, 3, padding=1, bias=False),
            nn.BatchNorm2d(c, affine=False),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 1, bias=True),
            nn.BatchNorm2d(c, affine=False),
        )

    def forward(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skips = self.encoder(gray)
        heatmap = self.decoder(skips, gray.shape[-2:])
        return heatmap, self.features(skips[-1])
