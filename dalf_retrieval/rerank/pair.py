"""Verified correspondences between two image files, as ``dalf-retrieve match`` shows them."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_model.image_io import load_image

from ..methods import DEFAULT_BORDER_MARGIN, FeatureMethod, bounded_features
from ..scan import mask_for
from . import verified_matches


@dataclass(frozen=True)
class PairMatch:
    """Two images, their features and the verified (row in a, row in b) correspondences."""

    image_a: np.ndarray
    image_b: np.ndarray
    features_a: Features
    features_b: Features
    pairs: np.ndarray  # K x 2

    @property
    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """K x 2 pixel (x, y) of the matches in a and in b."""
        return self.features_a.keypoints[self.pairs[:, 0]], self.features_b.keypoints[self.pairs[:, 1]]


def _features(method: FeatureMethod, path: Path, mask: str | os.PathLike | None, border_margin: int) -> tuple[np.ndarray, Features]:
    image = load_image(path)
    mask = mask if mask is not None else mask_for(path)
    return image, bounded_features(method, image, mask, border_margin=border_margin)


def match_pair(
    method: FeatureMethod, a: str | os.PathLike, b: str | os.PathLike,
    mask_a: str | os.PathLike | None = None, mask_b: str | os.PathLike | None = None,
    border_margin: int = DEFAULT_BORDER_MARGIN,
) -> PairMatch:
    """Extract both images (inside the ``<stem>.mask.png`` beside each, unless a mask is
    given; none within ``border_margin`` of the border, as a new index) and verify their
    correspondences as re-ranking does."""
    image_a, features_a = _features(method, Path(a), mask_a, border_margin)
    image_b, features_b = _features(method, Path(b), mask_b, border_margin)
    return PairMatch(image_a, image_b, features_a, features_b, verified_matches(features_a, features_b))
