"""Per-image local features on disk: ``features/<sha[:2]>/<sha256>.npz``, keyed by the
image's content hash, holding ``keypoints`` (N x 2 float32, pixel x, y), ``scores`` (N,)
and ``descriptors`` (N x 128 float32). Written atomically; shared by identical files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dalf_model import Features

from .atomic import save_npz


class FeatureStore:
    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def path(self, sha256: str) -> Path:
        return self.folder / sha256[:2] / f"{sha256}.npz"

    def save(self, sha256: str, features: Features) -> None:
        save_npz(self.path(sha256), keypoints=features.keypoints, scores=features.scores, descriptors=features.descriptors)

    def load(self, sha256: str, image_size: tuple[int, int]) -> Features:
        """The stored features of an image whose pixels were ``image_size`` (height, width)."""
        with np.load(self.path(sha256)) as stored:
            return Features(stored["keypoints"], stored["scores"], stored["descriptors"], image_size)

    def descriptors(self, sha256: str) -> np.ndarray:
        with np.load(self.path(sha256)) as stored:
            return stored["descriptors"]

    def remove(self, sha256: str) -> None:
        self.path(sha256).unlink(missing_ok=True)
