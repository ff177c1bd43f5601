"""The complete DALF network (Potje et al., CVPR 2023, "Enhancing Deformable Local
Features by Jointly Learning to Detect and Describe Keypoints").

Built with random weights and no disk or network access; ``weights.load_state`` or
``load_dalf`` put the released checkpoint in. Module names match the checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import UNet
from .descriptor import FusionLayer, PolarHardNet
from .sampling import sample_at_keypoints
from .warper import TPSWarper

DETECTION_THRESHOLD = 25.0  # heat-map logit a keypoint must exceed (the reference's value)


@dataclass
class DenseOutput:
    """What the backbone computes once per image."""

    heatmap: torch.Tensor  # 1 x 1 x H x W logits
    features: torch.Tensor  # 1 x 64 x H/8 x W/8
    tps_features: torch.Tensor  # 1 x 128 x (H/8 - 2) x (W/8 - 2)


@dataclass
class SparseOutput:
    """Per-keypoint descriptors and their intermediate parts."""

    descriptors: torch.Tensor  # N x 128, L2-normalised
    invariant: torch.Tensor  # N x 64, polar HardNet output
    distinct: torch.Tensor  # N x 64, backbone features at the keypoints
    patches: torch.Tensor  # N x 1 x 32 x 32 polar patches


def parameter_dtype(module: nn.Module) -> torch.dtype:
    """The dtype a module computes in (that of its first parameter)."""
    return next(module.parameters()).dtype


def detect(
    heatmap: torch.Tensor,
    top_k: int,
    threshold: float = DETECTION_THRESHOLD,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """3 x 3 non-maximum suppression, threshold, optional mask, then the top_k by score.

    Args:
        heatmap: H x W logits.
        top_k: the most keypoints to keep.
        threshold: minimum logit.
        mask: optional H x W bool tensor; keypoints outside it are dropped before top_k.

    Returns:
        (N x 2 integer-valued float (x, y), N raw logits), sorted by descending logit.
    """
    peaks = F.max_pool2d(heatmap[None, None], 3, stride=1, padding=1)[0, 0]
    keep = (heatmap == peaks) & (heatmap > threshold)
    if mask is not None:
        keep &= mask
    ys, xs = torch.nonzero(keep, as_tuple=True)
    scores = heatmap[ys, xs]
    order = torch.argsort(scores, descending=True)[:top_k]  # tie order as the reference
    keypoints = torch.stack([xs[order], ys[order]], dim=1).to(heatmap.dtype)
    return keypoints, scores[order]


class DALF(nn.Module):
    """Detector (U-Net heat map) plus deformation-aware 128-d descriptor."""

    def __init__(self) -> None:
        super().__init__()
        self.net = UNet()
        self.tps_net = TPSWarper()
        self.hardnet = PolarHardNet()
        self.fusion_layer = FusionLayer()

    def dense(self, gray: torch.Tensor) -> DenseOutput:
        """Run the backbone on a 1 x 1 x H x W grayscale image in [0, 1].

        Runs in the backbone's own dtype (float32, or bfloat16 in fast mode); the outputs
        are float32.
        """
        heatmap, features = self.net(gray.to(parameter_dtype(self.net)))
        tps_features = self.tps_net.fcn(features)
        return DenseOutput(heatmap.float(), features.float(), tps_features.float())

    def describe(
        self,
        gray: torch.Tensor,
        dense: DenseOutput,
        keypoints: torch.Tensor,
        patch_batch: int | None = None,
        hardnet: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> SparseOutput:
        """Descriptors for N x 2 pixel keypoints of ``gray`` (1 x 1 x H x W).

        ``patch_batch`` runs the polar HardNet over that many patches at a time: chunks that
        stay in the CPU cache are several times faster than one huge batch. ``hardnet``
        runs in its place when given (a compiled copy: ``openvino_runtime``).
        """
        distinct = sample_at_keypoints(dense.features, keypoints, gray.shape[-2:], mode="bicubic")
        patches = self.polar_patches(gray, dense, keypoints)
        run = hardnet or self.hardnet
        hardnet_input = patches if hardnet else patches.to(parameter_dtype(self.hardnet))
        chunks = hardnet_input.split(patch_batch) if patch_batch else [hardnet_input]
        invariant = torch.cat([run(chunk) for chunk in chunks]).float()
        descriptors = self.fusion_layer(invariant, distinct)
        return SparseOutput(descriptors, invariant, distinct, patches)

    def polar_patches(self, gray: torch.Tensor, dense: DenseOutput, keypoints: torch.Tensor) -> torch.Tensor:
        """The N x 1 x 32 x 32 polar patches the TPS warper cuts around N x 2 pixel keypoints
        of ``gray``: the HardNet's input (int8 calibrates on them without describing)."""
        param_features = sample_at_keypoints(dense.tps_features, keypoints, gray.shape[-2:], mode="bilinear")
        theta = self.tps_net.theta(param_features)
        return self.tps_net.sample_patches(gray.float(), keypoints, theta)
