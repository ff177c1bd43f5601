"""Per-image local features on disk: ``features/<sha[:2]>/<sha256>.npz``, keyed by the
image's content hash, holding ``keypoints`` (N x 2 float32, pixel x, y), ``scores`` (N,)
and ``descriptors`` (N x 128 float16, half the size of float32: DALF's unit descriptors move
by under 1e-3, SIFT's integer and ORB's bit-valued ones not at all; an index of format 1
stored float32, which still reads). Written atomically; shared by identical files."""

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

    def save(self, sha256: str, features: Features) -> Features:
        """Store ``features``; returns them as stored (descriptors rounded to float16), so
        what the caller quantises is what later reads give back."""
        compact = features.descriptors.astype(np.float16)
        save_npz(self.path(sha256), keypoints=features.keypoints, scores=features.scores, descriptors=compact)
        return Features(features.keypoints, features.scores, compact.astype(np.float32), features.image_size)

    def load(self, sha256: str, image_size: tuple[int, int]) -> Features:
        """The stored features of an image whose pixels were ``image_size`` (height, width)."""
        with np.load(self.path(sha256)) as stored:
            return Features(stored["keypoints"], stored["scores"], stored["descriptors"].astype(np.float32), image_size)

    def descriptors(self, sha256: str) -> np.ndarray:
        """An image's stored descriptors as float32."""
        with np.load(self.path(sha256)) as stored:
            return stored["descriptors"].astype(np.float32)

    def remove(self, sha256: str) -> None:
        self.path(sha256).unlink(missing_ok=True)
