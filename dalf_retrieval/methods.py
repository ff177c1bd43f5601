"""Local feature methods compared by the benchmark, behind one small interface:
``extract(rgb, mask) -> descriptors`` (N x D float32, at most ``top_k``, inside the mask)."""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

from dalf_model import load_dalf

from .errors import RetrievalError

METHODS = ("dalf", "dalf-fast", "sift", "orb", "akaze")  # dalf-fast: the bfloat16 extractor


class FeatureMethod(Protocol):
    name: str
    config: str  # identifies settings that change the features (part of the cache key)

    def extract(self, rgb: np.ndarray, mask: np.ndarray | None) -> np.ndarray: ...


class DALFMethod:
    """DALF descriptors from ``dalf_model``."""

    def __init__(self, top_k: int = 1024, precision: str = "float32") -> None:
        self.name = "dalf" if precision == "float32" else "dalf-fast"
        self.extractor = load_dalf(precision=precision)
        self.top_k = top_k
        self.config = f"k{top_k}-{precision}-{self.extractor.weights_sha256[:12]}"

    def extract(self, rgb: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        return self.extractor.extract(rgb, mask=mask, top_k=self.top_k).descriptors


class OpenCVMethod:
    """SIFT, ORB or AKAZE from OpenCV: the ``top_k`` strongest keypoints inside the mask.
    ORB's binary descriptors become 0/1 float vectors so the same K-Means applies."""

    def __init__(self, name: str, top_k: int = 1024) -> None:
        self.name, self.top_k = name, top_k
        self.config = f"k{top_k}-opencv{cv2.__version__}"
        if name == "sift":
            self.detector, self.dim = cv2.SIFT_create(nfeatures=top_k), 128
        elif name == "orb":
            self.detector, self.dim = cv2.ORB_create(nfeatures=top_k), 256
        elif name == "akaze":
            if not hasattr(cv2, "AKAZE_create"):
                raise RetrievalError(
                    f"akaze is not in this OpenCV ({cv2.__version__}): OpenCV 5 moved it to "
                    "opencv-contrib-python-headless; install that instead of opencv-python-headless to use it"
                )
            self.detector = cv2.AKAZE_create()
            self.dim = 8 * self.detector.descriptorSize()
        else:
            raise RetrievalError(f"unknown method {name!r}")

    def extract(self, rgb: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        if gray.dtype != np.uint8:
            gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        mask_u8 = None if mask is None else mask.astype(np.uint8) * 255
        keypoints, descriptors = self.detector.detectAndCompute(gray, mask_u8)
        if descriptors is None or not keypoints:
            return np.zeros((0, self.dim), np.float32)
        order = np.argsort([-k.response for k in keypoints], kind="stable")[: self.top_k]
        descriptors = descriptors[order]
        if descriptors.dtype == np.uint8 and self.name != "sift":
            descriptors = np.unpackbits(descriptors, axis=1)
        return descriptors.astype(np.float32)


def make_method(name: str, top_k: int = 1024) -> FeatureMethod:
    if name not in METHODS:
        raise RetrievalError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    if name.startswith("dalf"):
        return DALFMethod(top_k, "bfloat16" if name == "dalf-fast" else "float32")
    return OpenCVMethod(name, top_k)
