"""DALF's training losses (``docs/dalf_architecture.md`` section 7, paper sec. 3).

The final loss is ``L_k + L_p + lambda * L_d``:

- ``L_k``, the keypoint term: REINFORCE on the repeatability reward of the sampled
  keypoints (``sampler.sample_keypoints``), ``-sum(reward * log_prob)``;
- ``L_p``, the regulariser: a small penalty per accepted keypoint, ``+sum(penalty * log_prob)``,
  which discourages detections that earn nothing;
- ``L_d``, the descriptor term: the hard-negative margin ranking loss summed over the
  distinct (backbone), invariant (polar HardNet) and fused descriptors.

``L_k + L_p`` is ``-sum((reward - penalty) * log_prob)`` over accepted keypoints, divided by
the number of sampled candidates of the pair so the scale does not grow with image size.
Rejected candidates earn neither reward nor penalty and so add no gradient.

The doc gives the border (16 px, in ``sampler``) and the 70 % matching gate; it gives no
values for tau, the penalty, the margin or lambda, so the defaults below are ours.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .sampler import KeypointSample

TAU = 3.0  # pixels; our default, the same 3 px as the MMA validation figure
PENALTY = 1e-3  # reward units per accepted keypoint; our default ("small" in the doc)
MATCH_GATE_START = 0.7  # training progress after which mismatched keypoints earn nothing (doc)
MARGIN = 1.0  # ranking-loss margin; HardNet's value, our default
LAMBDA = 1.0  # weight of the descriptor term; our default


@dataclass
class DetectorLoss:
    """The two detector terms of one image pair, plus the mean reward for progress display."""

    keypoint: torch.Tensor  # L_k
    penalty: torch.Tensor  # L_p
    mean_reward: torch.Tensor  # over both images' accepted keypoints, no gradient


def warp_keypoints(
    xy: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth positions in B of pixel keypoints of A.

    Args:
        xy: N x 2 (x, y) pixels of A (integer-valued; rounded to the nearest pixel).
        flow: H x W x 2 displacements (``pairs.Pair.flow``): A's pixel (x, y) lies at
            (x, y) + ``flow[y, x]`` in B.
        valid: H x W bool, where the flow is defined.

    Returns:
        (N x 2 positions in B, N bool: the keypoint's flow is valid).
    """
    height, width = valid.shape
    column = xy[:, 0].round().long().clamp(0, width - 1)
    row = xy[:, 1].round().long().clamp(0, height - 1)
    pixel = torch.stack([column, row], dim=1).to(xy.dtype)
    return pixel + flow[row, column].to(xy.dtype), valid[row, column].bool()


def geometric_matches(
    keypoints_a: torch.Tensor,
    keypoints_b: torch.Tensor,
    flow: torch.Tensor,
    valid: torch.Tensor,
    tau: float = TAU,
) -> torch.Tensor:
    """Na x Nb bool: A's keypoint i, mapped by the flow, lies within tau px of B's keypoint j.

    Distances are measured in B's frame for both directions, since the pairs generator
    provides the A -> B flow only: B's keypoint j is repeated when some A detection maps
    within tau of it.
    """
    warped, ok = warp_keypoints(keypoints_a, flow, valid)
    distance = torch.cdist(warped, keypoints_b.to(warped.dtype))
    return (distance <= tau) & ok[:, None]


def keypoint_rewards(
    keypoints_a: torch.Tensor,
    keypoints_b: torch.Tensor,
    descriptors_a: torch.Tensor | None,
    descriptors_b: torch.Tensor | None,
    flow: torch.Tensor,
    valid: torch.Tensor,
    progress: float,
    tau: float = TAU,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards (0 or 1) of each image's accepted keypoints.

    A keypoint earns 1 when a detection of the other image lies within tau px of its
    ground-truth position. From ``MATCH_GATE_START`` of training on it must also be matched
    correctly: its nearest neighbour among the other image's descriptors must be one of
    those geometrically close detections.

    Args:
        keypoints_a, keypoints_b: Na x 2 and Nb x 2 pixel (x, y) detections.
        descriptors_a, descriptors_b: Na x D and Nb x D descriptors of those detections;
            only read once the gate is open, so None before.
        flow, valid: the pair's A -> B flow (H x W x 2) and its validity (H x W).
        progress: fraction of training done, in [0, 1].
        tau: the repeatability radius in pixels.

    Returns:
        (Na rewards, Nb rewards), float, without gradient.
    """
    with torch.no_grad():
        close = geometric_matches(keypoints_a, keypoints_b, flow, valid, tau)
        reward_a = close.any(dim=1)
        reward_b = close.any(dim=0)
        if progress >= MATCH_GATE_START and close.numel() > 0:
            if descriptors_a is None or descriptors_b is None:
                raise ValueError("the matching gate is open: the detections' descriptors are needed")
            similarity = F.normalize(descriptors_a, dim=1) @ F.normalize(descriptors_b, dim=1).t()
            rows = torch.arange(close.shape[0], device=close.device)
            cols = torch.arange(close.shape[1], device=close.device)
            reward_a &= close[rows, similarity.argmax(dim=1)]
            reward_b &= close[similarity.argmax(dim=0), cols]
    return reward_a.to(keypoints_a.dtype), reward_b.to(keypoints_b.dtype)


def detector_loss(
    sample_a: KeypointSample,
    sample_b: KeypointSample,
    descriptors_a: torch.Tensor | None,
    descriptors_b: torch.Tensor | None,
    flow: torch.Tensor,
    valid: torch.Tensor,
    progress: float,
    tau: float = TAU,
    penalty: float = PENALTY,
) -> DetectorLoss:
    """REINFORCE terms ``L_k`` and ``L_p`` of one pair from both images' samples.

    ``descriptors_a`` / ``descriptors_b`` describe ``sample_a.keypoints`` /
    ``sample_b.keypoints`` (same order); they only gate the reward, get no gradient, and
    may be None before the gate opens.
    """
    reward_a, reward_b = keypoint_rewards(
        sample_a.keypoints, sample_b.keypoints, descriptors_a, descriptors_b, flow, valid, progress, tau
    )
    reward = torch.cat([reward_a, reward_b])
    log_prob = torch.cat([sample_a.keypoint_log_prob, sample_b.keypoint_log_prob])
    candidates = max(1, sample_a.xy.shape[0] + sample_b.xy.shape[0])
    mean_reward = reward.mean() if reward.numel() else reward.new_zeros(())
    return DetectorLoss(
        keypoint=-(reward * log_prob).sum() / candidates,
        penalty=penalty * log_prob.sum() / candidates,
        mean_reward=mean_reward,
    )


def descriptor_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Na x Nb Euclidean distances ``sqrt(2 - 2 a b^T)`` of L2-normalised rows.

    The inputs are normalised here (a no-op for the fused descriptor); the clamp keeps the
    square root's gradient finite where two descriptors coincide.
    """
    similarity = F.normalize(a, dim=1) @ F.normalize(b, dim=1).t()
    return torch.sqrt((2.0 - 2.0 * similarity).clamp(min=1e-6))


def descriptor_loss(
    a: torch.Tensor, b: torch.Tensor, margin: float = MARGIN, not_negative: torch.Tensor | None = None
) -> torch.Tensor:
    """HardNet's hard-negative margin ranking loss over corresponding rows of a and b.

    For each positive pair (a_i, b_i) the hardest negative is the closest non-matching
    descriptor in row i or column i of the distance matrix; the loss is
    ``mean(relu(margin + d_pos - d_neg))``. ``not_negative`` (N x N bool) marks further
    pairs that may not serve as negatives, such as keypoints a pixel or two apart, whose
    patches are nearly the same. With fewer than two pairs there are no negatives and the
    loss is zero.
    """
    if a.shape[0] < 2:
        return (a.sum() + b.sum()) * 0.0
    distance = descriptor_distances(a, b)
    positive = distance.diagonal()
    excluded = torch.eye(distance.shape[0], dtype=torch.bool, device=distance.device)
    if not_negative is not None:
        excluded = excluded | not_negative
    negatives = distance + 4.0 * excluded.to(distance.dtype)  # 4 > any distance of unit vectors
    hardest = torch.minimum(negatives.min(dim=1).values, negatives.min(dim=0).values)
    return F.relu(margin + positive - hardest).mean()


def combined_descriptor_loss(
    pairs: Sequence[tuple[torch.Tensor, torch.Tensor]],
    margin: float = MARGIN,
    not_negative: torch.Tensor | None = None,
) -> torch.Tensor:
    """``L_d``: the ranking loss summed over (A, B) descriptor pairs, e.g. the distinct,
    invariant and fused descriptors of the same corresponding keypoints."""
    return torch.stack([descriptor_loss(a, b, margin, not_negative) for a, b in pairs]).sum()


def total_loss(detector: DetectorLoss, descriptor: torch.Tensor, lam: float = LAMBDA) -> torch.Tensor:
    """The final loss ``L_k + L_p + lambda * L_d``."""
    return detector.keypoint + detector.penalty + lam * descriptor
