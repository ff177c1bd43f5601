"""Local feature methods behind one interface, used by the engine and the benchmark alike:
``extract(rgb, mask) -> Features`` (keypoints, scores, descriptors, image size), at most
``top_k`` by score, inside the mask.

- ``dalf``: DALF (``dalf_model``), in the precision the index records; ``dalf-fast``,
  ``dalf-openvino``, ``dalf-int8-hardnet`` and ``dalf-int8`` are the benchmark's names for
  DALF in bfloat16 and on OpenVINO in float32, with its HardNet in int8, and in int8;
- ``sift``, ``orb``, ``akaze`` (where the installed OpenCV has it): OpenCV's detectors;
  ORB's and AKAZE's binary descriptors become 0/1 float vectors so K-Means applies to them.
"""

from __future__ import annotations

import os

from ..errors import RetrievalError
from .base import FeatureMethod
from .bounded import DEFAULT_BORDER_MARGIN, DEFAULT_MAX_SIDE, bounded_features
from .dalf import PRECISION_OF, DALFMethod
from .opencv import OPENCV_METHODS, OpenCVMethod

ENGINE_METHODS = ("dalf", *OPENCV_METHODS)  # what an index can be built with
METHODS = ("dalf", *PRECISION_OF, *OPENCV_METHODS)  # what the benchmark compares


def make_method(name: str, top_k: int = 1024, precision: str = "float32", weights: str | os.PathLike | None = None) -> FeatureMethod:
    """The method called ``name``; ``precision`` and ``weights`` (the checkpoint; default:
    resolved as ``load_dalf`` does) apply to DALF (``PRECISION_OF`` fixes it for the others)."""
    if name not in METHODS:
        raise RetrievalError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    if name in PRECISION_OF:
        return DALFMethod(top_k=top_k, precision=PRECISION_OF[name], weights=weights)
    if name == "dalf":
        return DALFMethod(top_k=top_k, precision=precision, weights=weights)
    return OpenCVMethod(name, top_k)


__all__ = [
    "DEFAULT_MAX_SIDE", "ENGINE_METHODS", "METHODS", "DALFMethod", "FeatureMethod", "OpenCVMethod",
    "bounded_features", "make_method", "DEFAULT_BORDER_MARGIN",
]
