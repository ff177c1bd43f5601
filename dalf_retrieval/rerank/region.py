"""The second pass of a whole-photo query: the object's region, found by the first pass.

A user photographs a small object in clutter and queries with the whole photo: most of its
keypoints describe the background, which fills the first stage's histogram and takes matches
from the object. When the first pass finds a confident hit, its verified matches show where
the object is in the query. The region around them (padded) is extracted again, enlarged so
that the object gets the detector's full attention, and queried on its own, as if the user
had masked it. When the first pass finds nothing confident, the object may be too small in
the photo for DALF, which is not scale invariant: the whole photo is extracted enlarged
(``whole_photo``) and queried again. Either way the second pass is one more extraction and
re-ranking, and the enlargement never takes the longer side past the index's ``max_side``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from dalf_model import Features

REGION_PAD = 0.25  # of the verified matches' box, on each side, plus PAD_PIXELS
PAD_PIXELS = 24
MAX_REGION_FRACTION = 0.5  # a region covering more of the photo is the photo: no second pass
REGION_UPSCALE = 2.0  # the region is extracted enlarged up to this factor ...
MIN_MATCHES = 8  # verified matches needed to place a region


@dataclass(frozen=True)
class Region:
    """A box of the query image, in its pixels: [x0, x1) x [y0, y1)."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def area(self) -> int:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


def verified_region(points: np.ndarray, image_size: tuple[int, int]) -> Region | None:
    """The padded box around the query points of verified matches, or None when there are
    too few of them or the box is most of the image (``image_size``: height, width)."""
    if len(points) < MIN_MATCHES:
        return None
    height, width = image_size
    low, high = points.min(0), points.max(0)
    pad = REGION_PAD * (high - low) + PAD_PIXELS
    x0, y0 = np.floor(np.maximum(low - pad, 0)).astype(int)
    x1, y1 = np.ceil(np.minimum(high + pad + 1, (width, height))).astype(int)
    region = Region(int(x0), int(y0), int(x1), int(y1))
    if region.area > MAX_REGION_FRACTION * width * height:
        return None
    return region


def whole_photo(image_size: tuple[int, int]) -> Region:
    """The whole image as a region (``image_size``: height, width)."""
    return Region(0, 0, image_size[1], image_size[0])


def region_pixels(pixels: np.ndarray, region: Region, max_side: int) -> tuple[np.ndarray, float]:
    """The region's pixels enlarged by up to ``REGION_UPSCALE`` (no longer side over
    ``max_side``, 0: no limit), and the factor used."""
    crop = pixels[region.y0 : region.y1, region.x0 : region.x1]
    longer = max(crop.shape[:2])
    factor = REGION_UPSCALE if not max_side else max(1.0, min(REGION_UPSCALE, max_side / longer))
    if factor == 1.0:
        return np.ascontiguousarray(crop), 1.0
    size = (round(crop.shape[1] * factor), round(crop.shape[0] * factor))
    return cv2.resize(crop, size, interpolation=cv2.INTER_CUBIC), factor


def to_image(features: Features, region: Region, factor: float, image_size: tuple[int, int]) -> Features:
    """Features extracted from the enlarged region, in the whole image's pixels."""
    keypoints = (features.keypoints + 0.5) / factor - 0.5 + np.array([region.x0, region.y0], np.float32)
    return Features(keypoints.astype(np.float32), features.scores, features.descriptors, image_size)


def second_pass(
    pixels: np.ndarray, image_size: tuple[int, int], best_points: np.ndarray | None, max_side: int,
    extract: Callable[[np.ndarray], Features],
) -> Features | None:
    """The features of a whole photo's second query, in its pixels, or None when it gets
    none. ``best_points``: the query points of the confident best hit's verified matches
    (None: no confident best hit, so the whole photo, enlarged); ``extract`` gives the
    query's features of an image. None when the matches place no region, when the photo
    cannot be enlarged (it is at ``max_side`` already), or when nothing is found inside."""
    whole = whole_photo(image_size)
    region = whole if best_points is None else verified_region(best_points, image_size)
    if region is None:
        return None
    crop, factor = region_pixels(pixels, region, max_side)
    if factor == 1.0 and region == whole:
        return None  # the first pass again
    inside = extract(crop)
    if len(inside) == 0:
        return None
    return to_image(inside, region, factor, image_size)
