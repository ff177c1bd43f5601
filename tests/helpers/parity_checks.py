"""What must hold between this extractor and the stored reference outputs on any CPU.

The reference files record one CPU's float32 rounding. Another CPU, thread count or kernel
ISA rounds differently: the heat map moves by a few 1e-7 of its range, and keypoints whose
scores are tied or nearly tied (plateaus of equal logits, scores at the top-k cut-off) then
swap. So the checks allow exactly what a heat-map error of at most ``tol`` can change and
nothing more:

- the heat map is within ``tol`` (``HEATMAP_RELATIVE_TOL`` of its dynamic range) everywhere;
- every detected keypoint is one that an error of ``tol`` could make a keypoint (it is a
  3 x 3 maximum and above the threshold up to ``2 tol`` on the reference heat map);
- no keypoint that is certain (maximum and above threshold by more than ``2 tol``) is left
  out unless ``top_k`` is full of keypoints that score within ``2 tol`` of it or above;
- the order is the reference order wherever reference scores differ by more than ``2 tol``;
- descriptors computed at the reference keypoints match row by row.

A wrong layer, padding, grid or suppression moves the heat map or descriptors by orders of
magnitude more than this (``test_parity.py`` breaks the network on purpose to prove it).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from dalf_model import DALFExtractor
from dalf_model.image_io import to_gray_tensor

HEATMAP_RELATIVE_TOL = 1e-5  # measured cross-CPU/thread/ISA error: <= 7.2e-7 of the range
DESCRIPTOR_MIN_COSINE = 0.9999
PART_TOL = 1e-3  # patches and descriptor halves, absolute and relative


def heatmap_tolerance(reference: dict) -> float:
    """Largest heat-map error a correct float32 implementation may show on this image."""
    heatmap = reference["heatmap"]
    return HEATMAP_RELATIVE_TOL * float(heatmap.max() - heatmap.min())


def suppression_margin(heatmap: np.ndarray) -> np.ndarray:
    """Each pixel's logit minus the largest of its 8 neighbours (> 0: a strict 3 x 3 maximum)."""
    tensor = torch.from_numpy(heatmap)[None, None]
    padded = F.pad(tensor, (1, 1, 1, 1), value=-float("inf"))
    unfolded = F.unfold(padded, 3)[0].view(9, *heatmap.shape)
    neighbours = torch.cat([unfolded[:4], unfolded[5:]]).max(dim=0).values
    return (tensor[0, 0] - neighbours).numpy()


def check_heatmap(heatmap: np.ndarray, reference: dict) -> None:
    tol = heatmap_tolerance(reference)
    error = float(np.abs(heatmap - reference["heatmap"]).max())
    assert error <= tol, f"heat map differs by {error:.3g} (allowed {tol:.3g})"


def check_keypoints(keypoints: np.ndarray, scores: np.ndarray, reference: dict) -> None:
    """Keypoints as a set and in order, allowing only near-tie changes (module docstring)."""
    heatmap, top_k, threshold = reference["heatmap"], int(reference["top_k"]), float(reference["threshold"])
    tol = heatmap_tolerance(reference)
    margin = suppression_margin(heatmap)
    possible = (heatmap > threshold - tol) & (margin >= -2 * tol)
    certain = (heatmap > threshold + tol) & (margin > 2 * tol)

    xy = keypoints.astype(np.int64)
    assert np.array_equal(xy, keypoints), "keypoints are not integer pixels"
    xs, ys = xy[:, 0], xy[:, 1]
    assert len(set(zip(xs.tolist(), ys.tolist()))) == len(xy), "a keypoint is reported twice"
    impossible = int((~possible[ys, xs]).sum())
    assert impossible == 0, f"{impossible} keypoints are not maxima above the threshold in the reference"

    low, high = min(top_k, int(certain.sum())), min(top_k, int(possible.sum()))
    assert low <= len(xy) <= high, f"{len(xy)} keypoints, expected between {low} and {high}"

    values = heatmap[ys, xs]
    score_error = float(np.abs(scores - values).max(initial=0.0))
    assert score_error <= tol, f"scores differ from the reference heat map by {score_error:.3g}"
    earlier_min = np.minimum.accumulate(values)
    out_of_order = int((values[1:] > earlier_min[:-1] + 2 * tol).sum())
    assert out_of_order == 0, f"{out_of_order} keypoints outrank better-separated ones"

    missed = certain.copy()
    missed[ys, xs] = False
    if len(xy) < top_k:
        assert not missed.any(), f"{int(missed.sum())} certain keypoints are missing"
    else:
        floor = values.min() + 2 * tol
        left_out = int((heatmap[missed] > floor).sum())
        assert left_out == 0, f"{left_out} certain keypoints scoring above the cut-off are missing"


def shared_rows(keypoints: np.ndarray, reference: dict) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ours, reference's) of the keypoints both sides detected."""
    theirs = {tuple(p): j for j, p in enumerate(reference["xy"].tolist())}
    ours = [tuple(p) for p in keypoints.astype(np.int64).tolist()]
    pairs = [(i, theirs[p]) for i, p in enumerate(ours) if p in theirs]
    ours, refs = np.array(pairs, dtype=np.int64).reshape(-1, 2).T
    return ours, refs


def min_cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float((a * b).sum(axis=1).min(initial=1.0))


@torch.inference_mode()
def check_described_at_reference_keypoints(
    extractor: DALFExtractor, reference: dict, min_cos: float = DESCRIPTOR_MIN_COSINE, part_tol: float = PART_TOL,
    rows: int | None = None,
) -> None:
    """The descriptor path on the reference's own keypoints (the first ``rows``; None: all),
    row by row: independent of which near-tied keypoints detection kept on this CPU."""
    gray = to_gray_tensor(reference["image"])
    dense = extractor.inference_network.dense(gray)
    keypoints = torch.from_numpy(reference["xy"][:rows].astype(np.float32))
    sparse = extractor.inference_network.describe(gray, dense, keypoints, patch_batch=extractor.patch_batch)
    np.testing.assert_allclose(sparse.patches[:16].numpy(), reference["patches_first16"], atol=part_tol)
    np.testing.assert_allclose(sparse.distinct.numpy(), reference["desc_distinct_raw"][:rows], atol=part_tol, rtol=part_tol)
    np.testing.assert_allclose(sparse.invariant.numpy(), reference["desc_invariant_raw"][:rows], atol=part_tol, rtol=part_tol)
    cosine = min_cosine(sparse.descriptors.numpy(), reference["desc"][:rows])
    assert cosine > min_cos, f"descriptor cosine {cosine:.6f} at the reference keypoints"


def check_extraction(extractor: DALFExtractor, reference: dict, min_cos: float = DESCRIPTOR_MIN_COSINE) -> None:
    """The user-facing ``extract``: keypoints (as above) and descriptors of shared keypoints."""
    features = extractor.extract(reference["image"], top_k=int(reference["top_k"]))
    check_keypoints(features.keypoints, features.scores, reference)
    ours, refs = shared_rows(features.keypoints, reference)
    assert len(ours) > 0, "no keypoint in common with the reference"
    cosine = min_cosine(features.descriptors[ours], reference["desc"][refs])
    assert cosine > min_cos, f"descriptor cosine {cosine:.6f} on shared keypoints"


@torch.inference_mode()
def check_all(extractor: DALFExtractor, reference: dict) -> None:
    """Every parity check of one reference file, the heat map first."""
    gray = to_gray_tensor(reference["image"])
    check_heatmap(extractor.inference_network.dense(gray).heatmap[0, 0].numpy(), reference)
    check_described_at_reference_keypoints(extractor, reference)
    check_extraction(extractor, reference)
