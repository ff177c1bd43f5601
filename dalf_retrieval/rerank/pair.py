"""Verified correspondences between two image files, as ``dalf-retrieve match`` shows them."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_model.image_io import load_image

from ..engine import Hit, RetrievalEngine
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


def explain_hits(engine: RetrievalEngine, image: str | os.PathLike, mask: str | os.PathLike | None,
                 hits: list[Hit], folder: str | os.PathLike) -> list[Path]:
    """For each hit, ``<rank>_<name>.png`` in ``folder``: the query beside the hit with the
    correspondences re-ranking verified between them. Returns the files written."""
    from .draw import draw_matches

    query = engine.query_image_features(image, mask)
    query_pixels = load_image(image)
    written = []
    for hit in hits:
        path, stored = engine.stored(hit.id)
        pairs = verified_matches(query, stored)
        target = Path(folder) / f"{hit.rank:02d}_{Path(hit.path).with_suffix('').as_posix().replace('/', '_')}.png"
        query_name = Path(image).name if isinstance(image, (str, os.PathLike)) else "query"
        draw_matches(query_pixels, load_image(path), query.keypoints[pairs[:, 0]], stored.keypoints[pairs[:, 1]], target,
                     (query_name, f"#{hit.rank} {hit.path}"))
        written.append(target)
    return written
