"""``Features``: what extraction gives for one image, free of PyTorch (the engine, its
stores and the command line hold features without loading the network)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DESCRIPTOR_DIM = 128  # DALF's descriptor length


@dataclass(frozen=True)
class Features:
    """Local features of one image, in original-image pixel coordinates."""

    keypoints: np.ndarray  # float32 (N, 2) pixel (x, y), by descending score
    scores: np.ndarray  # float32 (N,) raw heat-map logit at each keypoint
    descriptors: np.ndarray  # float32 (N, 128), L2-normalised
    image_size: tuple[int, int]  # (height, width) of the input image

    def __len__(self) -> int:
        return len(self.keypoints)

    @classmethod
    def empty(cls, image_size: tuple[int, int], descriptor_dim: int = DESCRIPTOR_DIM) -> Features:
        return cls(
            np.zeros((0, 2), np.float32),
            np.zeros(0, np.float32),
            np.zeros((0, descriptor_dim), np.float32),
            image_size,
        )
