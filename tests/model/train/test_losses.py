"""The training-time keypoint sampler and the loss terms on small hand-made cases."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dalf_model.train import losses
from dalf_model.train.sampler import KeypointSample, cell_logits, sample_keypoints


def identity_flow(height: int, width: int) -> torch.Tensor:
    """H x W x 2 flow (displacements, as ``pairs`` makes them) mapping every pixel (x, y) of
    A to (x, y) in B."""
    return torch.zeros(height, width, 2)


def fixed_sample(xy: list[list[float]]) -> KeypointSample:
    """Accepted keypoints at given positions, with zero log-probabilities."""
    points = torch.tensor(xy, dtype=torch.float32)
    n = points.shape[0]
    return KeypointSample(points, torch.ones(n, dtype=torch.bool), torch.zeros(n))


def test_cells_are_row_major_and_their_probabilities_sum_to_one():
    logits = torch.arange(16 * 24, dtype=torch.float32).reshape(16, 24)
    cells = cell_logits(logits)
    assert cells.shape == (6, 64)
    assert torch.equal(cells[1], logits[0:8, 8:16].flatten())
    assert torch.equal(cells[4], logits[8:16, 8:16].flatten())
    sums = F.log_softmax(cell_logits(torch.randn(40, 40)), dim=1).exp().sum(dim=1)
    assert torch.allclose(sums, torch.ones_like(sums))


def test_log_prob_is_position_plus_accept_decision():
    logits = torch.randn(48, 64, generator=torch.Generator().manual_seed(1)) * 2.0
    sample = sample_keypoints(logits, border=0, generator=torch.Generator().manual_seed(2))
    assert sample.xy.shape == (48, 2) and sample.accepted.shape == (48,)
    assert 0 < int(sample.accepted.sum()) < 48  # both decisions occur
    for (x, y), accepted, log_prob in zip(sample.xy.long().tolist(), sample.accepted, sample.log_prob):
        top, left = y - y % 8, x - x % 8
        cell = logits[top : top + 8, left : left + 8].flatten()
        chosen = logits[y, x]
        decision = F.logsigmoid(chosen) if accepted else F.logsigmoid(-chosen)
        expected = F.log_softmax(cell, dim=0)[8 * (y % 8) + x % 8] + decision
        assert torch.isclose(log_prob, expected, atol=1e-5)


def test_sampling_is_seedable():
    logits = torch.randn(64, 64)
    first = sample_keypoints(logits, generator=torch.Generator().manual_seed(7))
    second = sample_keypoints(logits, generator=torch.Generator().manual_seed(7))
    assert torch.equal(first.xy, second.xy) and torch.equal(first.accepted, second.accepted)


def test_empirical_frequencies_match_softmax_and_sigmoid():
    block = torch.randn(8, 8, generator=torch.Generator().manual_seed(3)) * 1.5
    logits = block.repeat(50, 50)  # 2,500 identical cells per draw
    generator = torch.Generator().manual_seed(4)
    draws = [sample_keypoints(logits, border=0, generator=generator) for _ in range(8)]
    xy = torch.cat([d.xy for d in draws]).long()
    accepted = torch.cat([d.accepted for d in draws])
    position = 8 * (xy[:, 1] % 8) + xy[:, 0] % 8
    frequency = torch.bincount(position, minlength=64).float() / position.numel()
    softmax = F.softmax(block.flatten(), dim=0)
    assert (frequency - softmax).abs().max() < 0.006
    expected_accept = (softmax * torch.sigmoid(block.flatten())).sum()
    assert abs(accepted.float().mean() - expected_accept) < 0.01


def test_border_keypoints_are_dropped():
    logits = torch.zeros(64, 64)
    logits[::8, ::8] = 50.0  # every cell picks (and accepts) its top-left pixel
    inner = sample_keypoints(logits, border=16, generator=torch.Generator().manual_seed(0))
    assert inner.xy.shape[0] == 16  # x, y in {16, 24, 32, 40}
    assert bool(((inner.xy >= 16) & (inner.xy < 48)).all())
    assert sample_keypoints(logits, border=0).xy.shape[0] == 64


def test_reward_on_identity_flow():
    flow, valid = identity_flow(64, 64), torch.ones(64, 64, dtype=torch.bool)
    a = torch.tensor([[20.0, 20.0], [30.0, 30.0], [40.0, 25.0]])
    b = torch.tensor([[21.0, 20.0], [45.0, 45.0]])
    descriptors = torch.randn(3, 8), torch.randn(2, 8)
    reward_a, reward_b = losses.keypoint_rewards(a, b, *descriptors, flow, valid, 0.0, tau=3.0)
    assert reward_a.tolist() == [1.0, 0.0, 0.0]
    assert reward_b.tolist() == [1.0, 0.0]


def test_reward_on_shifted_flow_and_invalid_pixels():
    flow = identity_flow(64, 64) + torch.tensor([5.0, -3.0])
    valid = torch.ones(64, 64, dtype=torch.bool)
    a = torch.tensor([[20.0, 20.0], [30.0, 40.0]])
    b = torch.tensor([[25.0, 17.0], [20.0, 20.0], [35.0, 37.0]])
    descriptors = torch.randn(2, 8), torch.randn(3, 8)
    reward_a, reward_b = losses.keypoint_rewards(a, b, *descriptors, flow, valid, 0.0, tau=1.0)
    assert reward_a.tolist() == [1.0, 1.0]
    assert reward_b.tolist() == [1.0, 0.0, 1.0]
    valid[40, 30] = False
    reward_a, reward_b = losses.keypoint_rewards(a, b, *descriptors, flow, valid, 0.0, tau=1.0)
    assert reward_a.tolist() == [1.0, 0.0]
    assert reward_b.tolist() == [1.0, 0.0, 0.0]


def test_matching_gate_applies_from_70_percent():
    flow, valid = identity_flow(64, 64), torch.ones(64, 64, dtype=torch.bool)
    points = torch.tensor([[20.0, 20.0], [40.0, 40.0]])
    right, swapped = torch.eye(2), torch.eye(2)[[1, 0]]
    for progress, desc_b, expected in [(0.5, swapped, 1.0), (0.8, swapped, 0.0), (0.8, right, 1.0)]:
        reward_a, reward_b = losses.keypoint_rewards(
            points, points, torch.eye(2), desc_b, flow, valid, progress
        )
        assert reward_a.tolist() == [expected] * 2 and reward_b.tolist() == [expected] * 2


def test_ranking_loss_zero_when_separated_positive_otherwise():
    a = torch.eye(4)
    assert losses.descriptor_loss(a, a.clone()) == 0.0  # d_pos ~ 0, every negative at sqrt(2)
    assert losses.descriptor_loss(a, a[[1, 0, 2, 3]]) > 0.0
    noisy = losses.descriptor_loss(a, F.normalize(a + 0.8 * torch.randn(4, 4), dim=1))
    assert noisy > 0.0
    assert losses.descriptor_loss(a[:1], a[:1]) == 0.0  # no negatives


def test_gradients_flow_through_every_term():
    logits = (torch.randn(48, 48) * 2.0).requires_grad_()
    sample_a = sample_keypoints(logits, generator=torch.Generator().manual_seed(5))
    sample_b = sample_keypoints(logits, generator=torch.Generator().manual_seed(6))
    flow, valid = identity_flow(48, 48), torch.ones(48, 48, dtype=torch.bool)
    n_a, n_b = sample_a.keypoints.shape[0], sample_b.keypoints.shape[0]
    detector = losses.detector_loss(
        sample_a, sample_b, torch.randn(n_a, 8), torch.randn(n_b, 8), flow, valid, progress=0.9, tau=8.0
    )
    parts = [torch.randn(6, 64, requires_grad=True) for _ in range(6)]
    descriptor = losses.combined_descriptor_loss([(parts[i], parts[i + 1]) for i in (0, 2, 4)])
    loss = losses.total_loss(detector, descriptor)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    for part in parts:
        assert torch.isfinite(part.grad).all() and part.grad.abs().sum() > 0
    coincident = torch.ones(3, 4, requires_grad=True)  # identical descriptors: d at the clamp
    losses.descriptor_loss(coincident, coincident.detach().clone()).backward()
    assert torch.isfinite(coincident.grad).all()


def test_reinforce_raises_rewarded_logits_and_penalises_unrewarded_ones():
    flow, valid = identity_flow(8, 8), torch.ones(8, 8, dtype=torch.bool)
    for rewarded in (True, False):
        logits = torch.full((8, 8), 10.0, requires_grad=True)  # accepted with probability ~1
        sample = sample_keypoints(logits, border=0, generator=torch.Generator().manual_seed(0))
        assert bool(sample.accepted.all())
        x, y = sample.xy[0].long().tolist()
        other = fixed_sample([[x, y]] if rewarded else [[(x + 4) % 8, (y + 4) % 8]])
        detector = losses.detector_loss(sample, other, torch.eye(1), torch.eye(1), flow, valid, 0.0, tau=1.0)
        (detector.keypoint + detector.penalty).backward()
        assert detector.mean_reward == (1.0 if rewarded else 0.0)  # both images' keypoints
        assert (logits.grad[y, x] < 0) if rewarded else (logits.grad[y, x] > 0)


def test_rewards_read_the_flow_as_the_pair_generator_makes_it():
    import numpy as np

    from dalf_model.train.pairs import Perturbations, make_pair

    source = np.random.default_rng(0).random((96, 96)).astype(np.float32)
    pair = make_pair(source, (64, 64), 1.0, np.random.default_rng(1), Perturbations(photometric=False))
    rows, columns = np.nonzero(pair.valid[16:48, 16:48])
    chosen = np.random.default_rng(2).choice(len(rows), 10, replace=False)
    ys, xs = rows[chosen] + 16, columns[chosen] + 16
    a = torch.tensor(np.stack([xs, ys], axis=1), dtype=torch.float32)
    b = a + torch.from_numpy(pair.flow[ys, xs])  # where the generator says A's pixels went
    flow, valid = torch.from_numpy(pair.flow), torch.from_numpy(pair.valid)
    descriptors = torch.eye(10)
    reward_a, reward_b = losses.keypoint_rewards(a, b, descriptors, descriptors, flow, valid, 0.0, tau=0.5)
    assert reward_a.tolist() == [1.0] * 10 and reward_b.tolist() == [1.0] * 10
    moved = np.linalg.norm(pair.flow[ys, xs], axis=1) > 1.0
    unwarped, _ = losses.keypoint_rewards(a, a, descriptors, descriptors, flow, valid, 0.0, tau=0.5)
    assert moved.any() and (unwarped.numpy()[moved] == 0).all()  # B at A's own pixels is wrong where the warp moved them
