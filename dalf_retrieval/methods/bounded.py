"""The features an index keeps for an image, with the work per image bounded.

Every method sees the image downscaled so that its longer side is at most ``max_side``
(0: no limit), the mask shrunk by ``mask_margin``, and keypoints within ``border_margin``
pixels of the image's border (in the pixels the method sees) dropped before its ``top_k``:
DALF's detector fires along the border, where its training never looked (the reference
training drops keypoints within 16 pixels of it), and such keypoints look alike in every image,
so they match across unrelated ones. Keypoints come back in the original image's pixels and
``image_size`` is the original's. A 8000 x 6000 photo then costs what a
1600 x 1200 one does instead of gigabytes. The engine (indexing and queries) and the
benchmark both extract through here, so they see the same features.
"""

from __future__ import annotations

import os

import numpy as np

from dalf_model import Features
from dalf_model.image_io import fit_to_side, load_mask, shrink_mask, to_original

from ..config import DEFAULT_BORDER_MARGIN, DEFAULT_MAX_SIDE  # noqa: F401  (re-exported)
from .base import FeatureMethod



def inside_border(mask: np.ndarray | None, size: tuple[int, int], margin: int) -> np.ndarray | None:
    """``mask`` (H x W bool, or None: everything) less the pixels within ``margin`` of the
    border of an image of ``size`` (width, height)."""
    if margin <= 0:
        return mask
    width, height = size
    keep = np.zeros((height, width), bool) if mask is None else mask.copy()
    if mask is None:
        keep[margin : height - margin, margin : width - margin] = True
    else:
        keep[:margin], keep[height - margin :], keep[:, :margin], keep[:, width - margin :] = False, False, False, False
    return keep


def bounded_features(
    method: FeatureMethod,
    pixels: np.ndarray,
    mask: str | os.PathLike | np.ndarray | None = None,
    mask_margin: int = 0,
    max_side: int = DEFAULT_MAX_SIDE,
    border_margin: int = 0,
) -> Features:
    """``method``'s features of ``pixels`` inside ``mask`` (a path or array, non-zero =
    object) shrunk by ``mask_margin``, none within ``border_margin`` of the border, extracted
    at most ``max_side`` pixels on a side."""
    height, width = pixels.shape[:2]
    keep = None if mask is None else shrink_mask(load_mask(mask, (height, width)), mask_margin)
    small, keep, scale = fit_to_side(pixels, keep, max_side)
    features = method.extract(small, inside_border(keep, (small.shape[1], small.shape[0]), border_margin))
    if scale is None:
        return features
    return Features(to_original(features.keypoints, scale), features.scores, features.descriptors, (height, width))
