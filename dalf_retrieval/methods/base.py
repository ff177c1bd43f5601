"""What a feature method is to the engine and the benchmark."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from dalf_model import Features


class FeatureMethod(Protocol):
    name: str  # "dalf", "sift", "orb", "akaze"
    engine_name: str  # the method an index records ("dalf" for both DALF precisions)
    precision: str  # DALF's precision; "float32" for the others
    top_k: int
    descriptor_dim: int
    identity: str  # what the features depend on besides the settings (weights hash, OpenCV version)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        """At most ``top_k`` features by descending score, inside ``mask`` when given."""
        ...

    def with_top_k(self, top_k: int) -> FeatureMethod:
        """The same method keeping ``top_k`` keypoints (sharing any loaded model)."""
        ...

    @property
    def config(self) -> str:
        """Everything that changes the features, as one string (benchmark cache key)."""
        ...
