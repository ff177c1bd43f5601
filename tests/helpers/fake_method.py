"""A fake feature method for engine tests that need no weights and no network: corners and
small normalised patches, deterministic, a few milliseconds an image. The same pixels give
the same features, so an image finds itself; other images share little."""

from __future__ import annotations

import cv2
import numpy as np

from dalf_model import Features

PATCH = 8  # a keypoint's descriptor: the 8 x 8 patch around it (64-d), zero mean, unit length


class FakeMethod:
    """Implements ``dalf_retrieval.methods.FeatureMethod`` under the name "fake"."""

    name = engine_name = "fake"
    precision = "float32"
    descriptor_dim = PATCH * PATCH
    identity = "fake-1"

    def __init__(self, top_k: int = 1024) -> None:
        self.top_k = top_k

    @property
    def config(self) -> str:
        return f"k{self.top_k}-{self.identity}"

    def with_top_k(self, top_k: int) -> FakeMethod:
        return self if top_k == self.top_k else FakeMethod(top_k)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        gray = gray.astype(np.float32)
        size = gray.shape[:2]
        corners = cv2.goodFeaturesToTrack(gray, self.top_k, 0.01, 3, mask=None if mask is None else mask.astype(np.uint8))
        if corners is None:
            return Features.empty(size, self.descriptor_dim)
        xy = corners.reshape(-1, 2).astype(np.float32)
        patches = np.stack([cv2.getRectSubPix(gray, (PATCH, PATCH), (float(x), float(y))).ravel() for x, y in xy])
        patches -= patches.mean(1, keepdims=True)
        norms = np.linalg.norm(patches, axis=1, keepdims=True)
        keep = norms[:, 0] > 1e-6  # a flat patch describes nothing
        descriptors = (patches[keep] / norms[keep]).astype(np.float32)
        scores = np.linspace(1.0, 0.5, len(xy), dtype=np.float32)[keep]  # corners come strongest first
        return Features(xy[keep], scores, descriptors, size)
