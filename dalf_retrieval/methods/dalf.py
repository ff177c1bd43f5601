"""DALF features from ``dalf_model``."""

from __future__ import annotations

import os

import numpy as np

from dalf_model import DALFExtractor, Features, load_dalf
from dalf_model.descriptor import DESCRIPTOR_DIM
from dalf_model.extractor import OPENVINO_PRECISIONS
from dalf_model.openvino_runtime import model_version

PRECISION_OF = {"dalf-fast": "bfloat16", "dalf-openvino": "float32-openvino", "dalf-int8": "int8", "dalf-int8-hardnet": "int8-hardnet"}  # the benchmark's names of DALF in another precision


class DALFMethod:
    """DALF keypoints and descriptors; pass ``extractor`` to reuse a loaded one, else the
    checkpoint at ``weights`` (default: resolved as ``load_dalf`` does) is loaded."""

    engine_name = "dalf"
    descriptor_dim = DESCRIPTOR_DIM

    def __init__(
        self, extractor: DALFExtractor | None = None, top_k: int = 1024, precision: str = "float32",
        weights: str | os.PathLike | None = None,
    ) -> None:
        self.extractor = extractor or load_dalf(weights, precision=precision)
        self.precision = self.extractor.precision
        self.name = {precision: name for name, precision in PRECISION_OF.items()}.get(self.precision, "dalf")
        self.top_k = top_k
        self.identity = str(self.extractor.weights_sha256)

    @property
    def config(self) -> str:
        """What its features depend on; OpenVINO's models also on the runtime's versions."""
        runtime = f"-{model_version()}" if self.precision in OPENVINO_PRECISIONS else ""
        return f"k{self.top_k}-{self.precision}{runtime}-{self.identity[:12]}"

    def with_top_k(self, top_k: int) -> DALFMethod:
        return self if top_k == self.top_k else DALFMethod(self.extractor, top_k)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        return self.extractor.extract(image, mask=mask, top_k=self.top_k)
