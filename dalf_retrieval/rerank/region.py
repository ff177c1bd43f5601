"""The second pass of a query: the object's region, found by the first pass or given by its mask.

A user photographs a small object in clutter and queries with the whole photo: most of its
keypoints describe the background, which fills the first stage's histogram and takes matches
from the object. When the first pass finds a confident hit, its verified matches show where
the object is in the query. The region around them (padded) is extracted again, enlarged so
that the object gets the detector's full attention, and queried on its own, as if the user
had masked it. When the first pass finds nothing confident, the object may be too small in
the photo for DALF, which is not scale invariant: the whole photo is extracted enlarged
(``whole_photo``) and queried again. A masked query's object is where its mask is, and is
often as small: its second pass is the mask's box (``mask_region``), with the mask enlarged
too. Either way the second pass is one more extraction (in four tiles, for the enlarged whole
photo) and re-ranking at up to twice the first pass's scale; a region (the best hit's or the
mask's) is enlarged to no longer side than the first pass's image, so that it costs at most
the first extraction (the median whole-photo query on the tuning seed: 3.85 -> 3.5 s, the same
AUC), the whole photo to no longer side than the index's ``max_side``. The enlarged whole
photo is extracted in tiles (``tiled_features``), each with the query's keypoint budget: a
small object then gets the keypoints a large one would, where one extraction of the whole
spends most of its budget on the clutter around it. When that still leaves the first hit not
confident, the photo is extracted once more, three times enlarged in 3 x 3 tiles
(``WHOLE_PHOTO_PASSES``): a copy of an object at a third of its indexed size reaches the scale
DALF was trained at (the pasted probe's tilted copies: 5 -> 8 of 12 found first, float32).
A tiled pass has several budgets of keypoints, so its pairs need a higher significance to be
confident (``confidence.confidence_line``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from dalf_model import Features

REGION_PAD = 0.25  # of the verified matches' box, on each side, plus PAD_PIXELS
PAD_PIXELS = 24
MAX_REGION_FRACTION = 0.5  # a region covering more of the photo is the photo: no second pass
REGION_UPSCALE = 2.0  # the region is extracted enlarged up to this factor ...
MIN_MATCHES = 8  # verified matches needed to place a region
WHOLE_PHOTO_PASSES = ((2.0, 2), (3.0, 3))  # the whole photo's (enlargement, tiles a side), each pass when those before left the first hit not confident
TILE_OVERLAP = 0.1  # of a tile's cell, on each inner side: a keypoint near a cut is found away from its tile's border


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


def mask_region(mask: np.ndarray) -> Region | None:
    """The box around a query's mask, padded by ``PAD_PIXELS`` (None: an empty mask)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    height, width = mask.shape
    return Region(max(int(xs.min()) - PAD_PIXELS, 0), max(int(ys.min()) - PAD_PIXELS, 0),
                  min(int(xs.max()) + 1 + PAD_PIXELS, width), min(int(ys.max()) + 1 + PAD_PIXELS, height))


def whole_photo(image_size: tuple[int, int]) -> Region:
    """The whole image as a region (``image_size``: height, width)."""
    return Region(0, 0, image_size[1], image_size[0])


def first_pass_scale(photo_longer: int, max_side: int) -> float:
    """The scale the first pass extracted the photo at (downscaled to ``max_side``, 0: no limit)."""
    return min(1.0, max_side / photo_longer) if max_side else 1.0


def enlargement(region: Region, photo_longer: int, max_side: int, within_photo: bool, upscale: float = REGION_UPSCALE) -> float:
    """The factor a region's pixels are resized by for the second pass: ``upscale``
    times the first pass's scale, the longer side no longer than ``max_side``, nor,
    ``within_photo``, than the first pass's image (so that the second extraction costs at
    most the first)."""
    first_scale = first_pass_scale(photo_longer, max_side)
    limit = first_scale * photo_longer if within_photo else (max_side or np.inf)
    return min(upscale * first_scale, limit / max(region.x1 - region.x0, region.y1 - region.y0))


def enlarged(crop: np.ndarray, factor: float, interpolation: int = cv2.INTER_CUBIC) -> np.ndarray:
    """``crop`` resized by ``factor`` (itself, contiguous, at 1)."""
    if factor == 1.0:
        return np.ascontiguousarray(crop)
    return cv2.resize(crop, (round(crop.shape[1] * factor), round(crop.shape[0] * factor)), interpolation=interpolation)


def to_image(features: Features, region: Region, factor: float, image_size: tuple[int, int]) -> Features:
    """Features extracted from the enlarged region, in the whole image's pixels."""
    keypoints = (features.keypoints + 0.5) / factor - 0.5 + np.array([region.x0, region.y0], np.float32)
    return Features(keypoints.astype(np.float32), features.scores, features.descriptors, image_size)


def second_pass(
    pixels: np.ndarray, image_size: tuple[int, int], best_points: np.ndarray | None, max_side: int,
    extract: Callable[[np.ndarray, np.ndarray | None], Features], mask: np.ndarray | None = None, attempt: int = 0,
) -> Features | None:
    """The features of a query's second pass, in its pixels, or None when it gets none.
    ``mask``: a masked query's (H x W bool), whose box is enlarged with it; else a whole photo:
    ``best_points``, the query points of the confident best hit's verified matches (None: no
    confident best hit, so the whole photo, enlarged and tiled as ``WHOLE_PHOTO_PASSES`` says
    for this ``attempt``; a region or a mask has one attempt). ``extract`` gives the query's features
    of an image inside a mask (or none). None when no region is placed, when the mask's box
    or the whole photo cannot be enlarged (the photo is at ``max_side`` already, or the box is
    the photo's size), or more than the attempt before, or when nothing is found inside."""
    whole = whole_photo(image_size)
    if mask is not None:
        region = mask_region(mask)
    else:
        region = whole if best_points is None else verified_region(best_points, image_size)
    whole_query = mask is None and region == whole
    if region is None or attempt >= (len(WHOLE_PHOTO_PASSES) if whole_query else 1):
        return None
    upscale, tiles = WHOLE_PHOTO_PASSES[attempt] if whole_query else (REGION_UPSCALE, 1)
    photo_longer = max(image_size)
    factor = enlargement(region, photo_longer, max_side, within_photo=not whole_query, upscale=upscale)
    before = first_pass_scale(photo_longer, max_side) if attempt == 0 else enlargement(
        region, photo_longer, max_side, within_photo=False, upscale=WHOLE_PHOTO_PASSES[attempt - 1][0])
    if (mask is not None or region == whole) and factor <= 1.01 * before:
        return None  # the pass before again (the photo is at max_side already)
    crop = enlarged(pixels[region.y0 : region.y1, region.x0 : region.x1], factor)
    inside_mask = None if mask is None else enlarged(
        mask[region.y0 : region.y1, region.x0 : region.x1].astype(np.uint8), factor, cv2.INTER_NEAREST) > 0
    inside = tiled_features(crop, lambda tile: extract(tile, None), tiles) if tiles > 1 else extract(crop, inside_mask)
    if len(inside) == 0:
        return None
    return to_image(inside, region, factor, image_size)


def passes(
    pixels: np.ndarray, image_size: tuple[int, int], best_points: np.ndarray | None, max_side: int,
    extract: Callable[[np.ndarray, np.ndarray | None], Features], mask: np.ndarray | None = None,
) -> Iterator[Features]:
    """A query's second passes (``second_pass``, attempt by attempt), each extracted only when
    the caller asks for it (after the one before left its first hit not confident): one for a
    region or a mask, up to one per ``WHOLE_PHOTO_PASSES`` for a whole photo, ending at the
    first that gets none."""
    for attempt in range(len(WHOLE_PHOTO_PASSES)):
        inside = second_pass(pixels, image_size, best_points, max_side, extract, mask, attempt)
        if inside is None:
            return
        yield inside


def tiled_features(image: np.ndarray, extract: Callable[[np.ndarray], Features], tiles: int,
                   overlap: float = TILE_OVERLAP) -> Features:
    """The features of ``image`` extracted in a grid of ``tiles`` x ``tiles`` cells, each cell
    widened by ``overlap`` on its inner sides and extracted on its own (its own keypoint
    budget), keeping the keypoints that fall in the cell itself: none twice, none at a cut
    (the extractor drops a tile's border, which the overlap covers), in ``image``'s pixels and
    by descending score."""
    height, width = image.shape[:2]
    rows, columns = (np.linspace(0, side, tiles + 1).round().astype(int) for side in (height, width))
    found = []
    for y0, y1 in zip(rows[:-1], rows[1:]):
        for x0, x1 in zip(columns[:-1], columns[1:]):
            pad_y, pad_x = int(overlap * (y1 - y0)), int(overlap * (x1 - x0))
            cut = Region(max(x0 - pad_x, 0), max(y0 - pad_y, 0), min(x1 + pad_x, width), min(y1 + pad_y, height))
            tile = to_image(extract(np.ascontiguousarray(image[cut.y0 : cut.y1, cut.x0 : cut.x1])), cut, 1.0, (height, width))
            x, y = tile.keypoints[:, 0], tile.keypoints[:, 1]
            mine = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
            found.append((tile.keypoints[mine], tile.scores[mine], tile.descriptors[mine]))
    points, scores, descriptors = (np.concatenate([part[n] for part in found]) for n in range(3))
    order = np.argsort(-scores, kind="stable")
    return Features(points[order], scores[order], descriptors[order], (height, width))
