"""DALF features from ``dalf_model``."""

from __future__ import annotations

import os

from typing import TYPE_CHECKING

import numpy as np

from dalf_model import Features
from dalf_model.features import DESCRIPTOR_DIM
from dalf_model.precisions import OPENVINO_PRECISIONS

if TYPE_CHECKING:
    from dalf_model import DALFExtractor


class DALFMethod:
    """DALF keypoints and descriptors; pass ``extractor`` to reuse a loaded one, else the
    checkpoint at ``weights`` (default: resolved as ``load_dalf`` does) is loaded."""

    name = engine_name = "dalf"
    descriptor_dim = DESCRIPTOR_DIM

    def __init__(
        self, extractor: DALFExtractor | None = None, top_k: int = 1024, precision: str = "float32",
        weights: str | os.PathLike | None = None,
    ) -> None:
        if extractor is None:
            from dalf_model import load_dalf

            extractor = load_dalf(weights, precision=precision)
        self.extractor = extractor
        self.precision = self.extractor.precision
        self.top_k = top_k
        self.identity = str(self.extractor.weights_sha256)

    @property
    def config(self) -> str:
        """What its features depend on; OpenVINO's models also on the runtime's versions."""
        from dalf_model.openvino_runtime import model_version

        runtime = f"-{model_version()}" if self.precision in OPENVINO_PRECISIONS else ""
        return f"k{self.top_k}-{self.precision}{runtime}-{self.identity[:12]}"

    def with_top_k(self, top_k: int) -> DALFMethod:
        return self if top_k == self.top_k else DALFMethod(self.extractor, top_k)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        return self.extractor.extract(image, mask=mask, top_k=self.top_k)
