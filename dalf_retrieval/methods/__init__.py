"""Local feature methods behind one interface, used by the engine and the benchmark alike:
``extract(rgb, mask) -> Features`` (keypoints, scores, descriptors, image size), at most
``top_k`` by score, inside the mask.

- ``dalf``: DALF (``dalf_model``), in a precision (``dalf_model.precisions``: the index's,
  or the one a command's ``--precision`` names): one name for a precision everywhere;
- ``sift``, ``orb``, ``akaze`` (where the installed OpenCV has it): OpenCV's detectors;
  ORB's and AKAZE's binary descriptors become 0/1 float vectors so K-Means applies to them.
"""

from __future__ import annotations

import os

from ..errors import RetrievalError
from .base import FeatureMethod
from .bounded import DEFAULT_BORDER_MARGIN, DEFAULT_MAX_SIDE, bounded_features
from .dalf import DALFMethod
from .opencv import OPENCV_METHODS, OpenCVMethod

ENGINE_METHODS = ("dalf", *OPENCV_METHODS)  # what an index can be built with


def make_method(name: str, top_k: int = 1024, precision: str = "float32", weights: str | os.PathLike | None = None) -> FeatureMethod:
    """The method called ``name``; ``precision`` and ``weights`` (the checkpoint; default:
    resolved as ``load_dalf`` does) apply to DALF."""
    if name not in ENGINE_METHODS:
        raise RetrievalError(f"unknown method {name!r}; choose from {', '.join(ENGINE_METHODS)}")
    if name == "dalf":
        return DALFMethod(top_k=top_k, precision=precision, weights=weights)
    return OpenCVMethod(name, top_k)


__all__ = [
    "DEFAULT_MAX_SIDE", "ENGINE_METHODS", "DALFMethod", "FeatureMethod", "OpenCVMethod",
    "bounded_features", "make_method", "DEFAULT_BORDER_MARGIN",
]
