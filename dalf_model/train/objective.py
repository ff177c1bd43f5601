"""The training forward pass: a batch of synthetic pairs in, ``L_k + L_p + lambda * L_d`` out.

Per pair (A, B): keypoints are sampled on both heat maps (``sampler``); their rewards give
the detector terms (``losses.detector_loss``). For the descriptor term, A's detections whose
ground-truth position falls inside B are the correspondences: A is described at its
keypoints and B at those positions (sub-pixel), and the ranking loss runs over them.

What a stage computes (``docs/dalf_architecture.md`` section 7):

- stage 1 trains the backbone, whose only descriptor is the distinct one, so ``L_d`` is its
  ranking loss and the matching gate uses it;
- stage 2 trains the heat-map decoder, the warper, the polar HardNet and the fusion layer,
  so ``L_d`` sums the distinct, invariant and fused terms (the distinct one has no gradient
  left in this stage and is a constant) and the gate uses the fused descriptor.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from ..network import DALF
from ..sampling import sample_at_keypoints
from .losses import LAMBDA, MATCH_GATE_START, combined_descriptor_loss, detector_loss, warp_keypoints
from .pairs import PairBatch
from .sampler import CELL, sample_keypoints, within_border

STAGES = (1, 2)
CORRESPONDENCES = 128  # per pair at most, drawn at random from A's detections, for L_d
HARDNET_CHUNK = 128  # patches per polar HardNet call: 2-3x faster than all at once on CPUs
NEGATIVE_RADIUS = float(CELL)  # px in A: keypoints closer than a cell are not each other's negatives


@dataclass
class Descriptors:
    """Descriptors of several images' keypoints, concatenated in image order.

    ``invariant`` and ``fused`` are None in stage 1, which does not compute them.
    """

    distinct: torch.Tensor
    invariant: torch.Tensor | None
    fused: torch.Tensor | None

    def split(self, counts: list[int]) -> list[Descriptors]:
        """One ``Descriptors`` per image, ``counts`` keypoints each."""
        parts = [t.split(counts) if t is not None else [None] * len(counts) for t in (self.distinct, self.invariant, self.fused)]
        return [Descriptors(*items) for items in zip(*parts)]

    def pairs_with(self, other: Descriptors) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The (self, other) tensor pairs the ranking loss sums over."""
        mine = (self.distinct, self.invariant, self.fused)
        theirs = (other.distinct, other.invariant, other.fused)
        return [(a, b) for a, b in zip(mine, theirs) if a is not None]

    @property
    def matching(self) -> torch.Tensor:
        """The descriptor the matching gate uses: the fused one where computed."""
        return self.fused if self.fused is not None else self.distinct


@dataclass
class BatchLosses:
    """The loss of a batch and its terms (means over the pairs); ``total`` has the gradient."""

    total: torch.Tensor
    keypoint: float  # L_k
    penalty: float  # L_p
    descriptor: float  # L_d
    reward: float  # mean reward of the accepted keypoints
    keypoints: float  # accepted keypoints per image


def describe(model: DALF, images: torch.Tensor, dense, keypoints: list[torch.Tensor], stage: int) -> Descriptors:
    """Descriptors of ``keypoints[j]`` (N_j x 2 pixels, possibly sub-pixel) in ``images[j]``.

    All images' keypoints go through the warper's MLP together and their patches through
    the polar HardNet in chunks of ``HARDNET_CHUNK``, so that the BatchNorms see a batch
    of many keypoints, never one image's few alone."""
    size = images.shape[-2:]
    counts = [len(k) for k in keypoints]
    used = [j for j, count in enumerate(counts) if count]
    distinct = torch.cat([sample_at_keypoints(dense.features[j : j + 1], keypoints[j], size, "bicubic") for j in used])
    if stage == 1:
        return Descriptors(distinct, None, None)
    parameters = torch.cat([sample_at_keypoints(dense.tps_features[j : j + 1], keypoints[j], size, "bilinear") for j in used])
    theta = model.tps_net.theta(parameters).split([counts[j] for j in used])
    patches = torch.cat([model.tps_net.sample_patches(images[j : j + 1], keypoints[j], t) for j, t in zip(used, theta)])
    invariant = torch.cat([model.hardnet(chunk) for chunk in patches.split(HARDNET_CHUNK)])
    return Descriptors(distinct, invariant, model.fusion_layer(invariant, distinct))


@contextlib.contextmanager
def evaluation_mode(model: nn.Module):
    """Run ``model`` in eval mode (BatchNorm on its running statistics, which stay as they
    are; no dropout), then put every module back in the mode it had."""
    modes = {module: module.training for module in model.modules()}
    model.eval()
    try:
        yield
    finally:
        for module, training in modes.items():
            module.train(training)


def batch_losses(
    model: DALF,
    batch: PairBatch,
    stage: int,
    progress: float,
    generator: torch.Generator | None = None,
    correspondences: int = CORRESPONDENCES,
    lam: float = LAMBDA,
) -> BatchLosses:
    """The loss of one batch of pairs at ``progress`` (fraction of training done).

    Tensors of ``batch`` must be on the model's device, as must ``generator``.
    """
    if stage not in STAGES:
        raise ValueError(f"stage must be 1 or 2, got {stage}")
    count = batch.a.shape[0]
    images = torch.cat([batch.a, batch.b])
    size = tuple(images.shape[-2:])
    dense = model.dense(images)
    samples = [sample_keypoints(dense.heatmap[j, 0], generator=generator) for j in range(2 * count)]

    anchors, targets = [], []  # per pair: A's keypoints and their positions in B
    for i in range(count):
        xy = samples[i].keypoints
        warped, valid = warp_keypoints(xy, batch.flow[i], batch.valid[i])
        chosen = torch.nonzero(valid & within_border(warped, size))[:, 0]
        if len(chosen) > correspondences:
            order = torch.randperm(len(chosen), generator=generator, device=chosen.device)
            chosen = chosen[order[:correspondences]]
        anchors.append(xy[chosen])
        targets.append(warped[chosen])
    counts = [len(k) for k in anchors]
    if sum(counts) >= 2:  # the warper's BatchNorm needs two rows
        described = describe(model, images, dense, anchors + targets, stage).split(counts + counts)
    else:
        described = []

    detected = [s.keypoints for s in samples]
    gated = progress >= MATCH_GATE_START and any(len(k) for k in detected)
    if gated:  # descriptors of every detection, to check that each one matches correctly
        with torch.no_grad(), evaluation_mode(model):
            gate = describe(model, images, dense, detected, stage).split([len(k) for k in detected])

    keypoint_terms, penalty_terms, descriptor_terms, rewards = [], [], [], []
    for i in range(count):
        a, b = samples[i], samples[count + i]
        gate_a, gate_b = (gate[i].matching, gate[count + i].matching) if gated else (None, None)
        detector = detector_loss(a, b, gate_a, gate_b, batch.flow[i], batch.valid[i], progress)
        keypoint_terms.append(detector.keypoint)
        penalty_terms.append(detector.penalty)
        rewards.append(detector.mean_reward)
        if described and counts[i] >= 2:
            near = torch.cdist(anchors[i], anchors[i]) < NEGATIVE_RADIUS
            descriptor_terms.append(combined_descriptor_loss(described[i].pairs_with(described[count + i]), not_negative=near))
    keypoint = torch.stack(keypoint_terms).mean()
    penalty = torch.stack(penalty_terms).mean()
    descriptor = torch.stack(descriptor_terms).mean() if descriptor_terms else keypoint.new_zeros(())
    accepted = sum(len(k) for k in detected) / len(detected)
    return BatchLosses(
        total=keypoint + penalty + lam * descriptor,
        keypoint=float(keypoint.detach()),
        penalty=float(penalty.detach()),
        descriptor=float(descriptor.detach()),
        reward=float(torch.stack(rewards).mean()),
        keypoints=accepted,
    )
