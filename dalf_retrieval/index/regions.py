"""The regions of a whole photo that the first stage searches with besides the photo itself.

A small object in a cluttered photo owns a small share of the photo's visual words, so the
photo's BoVW vector ranks the object's views low: on the hard preset's tuning seed, 28% of
the relevant views of whole-photo queries (DALF; SIFT 43%) were outside the shortlist of 100
that re-ranking verifies. The vector of a window around the object is mostly its words. The
first stage therefore also searches with the vectors of overlapping windows (half the photo's
width and height, a quarter apart: 9) and the shortlist takes each ranking's best in turn,
rank by rank: the photo's first, then each window's. On that seed this shortlisted 82% of
the relevant views for DALF (72% from the photo alone) and 67% for SIFT (57%), at the same
shortlist size, so re-ranking costs the same; each window is one more search of the vectors.
"""

from __future__ import annotations

import numpy as np

WINDOW, STRIDE = 0.5, 0.25  # of the photo's width and height
MIN_KEYPOINTS = 20  # a window with fewer is left out: too few words to rank by


def region_masks(keypoints: np.ndarray, image_size: tuple[int, int]) -> list[np.ndarray]:
    """For each window holding at least ``MIN_KEYPOINTS`` of ``keypoints`` (N x 2 pixel x, y
    in an image of ``image_size``, height and width), which keypoints lie in it."""
    height, width = image_size
    starts = np.arange(0.0, 1.0 - WINDOW + 1e-9, STRIDE)
    masks = []
    for fy in starts:
        for fx in starts:
            x0, y0 = fx * width, fy * height
            inside = ((keypoints[:, 0] >= x0) & (keypoints[:, 0] < x0 + WINDOW * width)
                      & (keypoints[:, 1] >= y0) & (keypoints[:, 1] < y0 + WINDOW * height))
            if inside.sum() >= MIN_KEYPOINTS:
                masks.append(inside)
    return masks


def interleaved(rankings: list[list[tuple[int, float]]], count: int) -> list[tuple[int, float]]:
    """The first ``count`` distinct ids of ``rankings`` (each (id, score) best first), taking
    each ranking's next in turn, rank by rank; an id keeps its best score of all."""
    best: dict[int, float] = {}
    for ranking in rankings:
        for image_id, score in ranking:
            best[image_id] = max(score, best.get(image_id, score))
    chosen: dict[int, None] = {}
    for rank in range(max(map(len, rankings), default=0)):
        for ranking in rankings:
            if rank < len(ranking) and len(chosen) < count:
                chosen.setdefault(ranking[rank][0])
    return [(image_id, best[image_id]) for image_id in chosen]
