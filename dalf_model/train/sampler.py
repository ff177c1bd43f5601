"""Training-time keypoint sampling (``docs/dalf_architecture.md`` section 7).

At inference DALF detects keypoints by non-maximum suppression on the heat-map logits
``M``; that choice is not differentiable, so training samples keypoints instead and learns
the detector by policy gradient (REINFORCE, see ``losses.py``). The heat map is split
into 8 x 8 cells; in each cell a categorical over the 64 logits picks one pixel, then a
Bernoulli whose logit is that pixel's logit accepts or rejects it. The log-probability of
the whole decision (position + accept/reject) is what REINFORCE needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

CELL = 8  # cell side in pixels
BORDER = 16  # keypoints closer than this to the image border are dropped (doc sec. 7)


@dataclass
class KeypointSample:
    """One image's sampled candidates, one per 8 x 8 cell that survived the border drop.

    ``xy`` holds integer-valued float pixel coordinates (x = column, y = row), as
    ``network.detect`` returns them; ``log_prob`` is differentiable w.r.t. the logits.
    """

    xy: torch.Tensor  # K x 2, the chosen pixel of each cell
    accepted: torch.Tensor  # K bool, the Bernoulli outcome
    log_prob: torch.Tensor  # K, log p(position) + log p(accept decision)

    @property
    def keypoints(self) -> torch.Tensor:
        """N x 2 (x, y) of the accepted candidates: this image's detections."""
        return self.xy[self.accepted]

    @property
    def keypoint_log_prob(self) -> torch.Tensor:
        """N log-probabilities of the accepted candidates, aligned with ``keypoints``."""
        return self.log_prob[self.accepted]


def cell_logits(logits: torch.Tensor) -> torch.Tensor:
    """Rearrange an H x W logit map into (H/8 * W/8) x 64 rows, one per cell.

    Cells are in row-major order over the cell grid, and within a cell the 64 entries are
    row-major too (entry ``8 * dy + dx``). A partial cell at the bottom or right edge (H or
    W not a multiple of 8) is left out: it lies inside the border margin anyway.
    """
    rows, cols = logits.shape[0] // CELL, logits.shape[1] // CELL
    cropped = logits[: rows * CELL, : cols * CELL]
    return cropped.reshape(rows, CELL, cols, CELL).permute(0, 2, 1, 3).reshape(rows * cols, CELL * CELL)


def sample_keypoints(
    logits: torch.Tensor,
    border: int = BORDER,
    generator: torch.Generator | None = None,
) -> KeypointSample:
    """Sample one candidate per 8 x 8 cell of the heat-map logits and accept or reject it.

    Args:
        logits: H x W heat-map logits (``DenseOutput.heatmap[0, 0]``), before any sigmoid.
        border: candidates with x or y closer than this to the image edge are dropped.
        generator: makes the draws reproducible; it must live on ``logits``' device.

    Returns:
        The surviving candidates with their accept mask and log-probabilities.
    """
    height, width = logits.shape
    cells = cell_logits(logits)
    cols = width // CELL
    position_log_prob = F.log_softmax(cells, dim=1)
    choice = torch.multinomial(position_log_prob.detach().exp(), 1, generator=generator)
    chosen_logit = cells.gather(1, choice)[:, 0]
    draw = torch.rand(chosen_logit.shape, generator=generator, device=logits.device, dtype=logits.dtype)
    accepted = draw < torch.sigmoid(chosen_logit.detach())
    decision_log_prob = torch.where(accepted, F.logsigmoid(chosen_logit), F.logsigmoid(-chosen_logit))
    log_prob = position_log_prob.gather(1, choice)[:, 0] + decision_log_prob

    cell_index = torch.arange(cells.shape[0], device=logits.device)
    x = (cell_index % cols) * CELL + choice[:, 0] % CELL
    y = (cell_index // cols) * CELL + choice[:, 0] // CELL
    xy = torch.stack([x, y], dim=1).to(logits.dtype)
    inside = within_border(xy, (height, width), border)
    return KeypointSample(xy[inside], accepted[inside], log_prob[inside])


def within_border(xy: torch.Tensor, size: tuple[int, int], border: int = BORDER) -> torch.Tensor:
    """N bool: the (x, y) point, pixel or sub-pixel, lies at least ``border`` px inside an
    image of ``size`` (H, W)."""
    height, width = size
    return (xy[:, 0] >= border) & (xy[:, 0] <= width - 1 - border) & (xy[:, 1] >= border) & (xy[:, 1] <= height - 1 - border)
