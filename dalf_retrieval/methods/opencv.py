"""SIFT, ORB and AKAZE from OpenCV, as baselines and as engine methods."""

from __future__ import annotations

import cv2
import numpy as np

from dalf_model import Features

from ..errors import RetrievalError

OPENCV_METHODS = ("sift", "orb", "akaze")


class OpenCVMethod:
    """An OpenCV detector: the ``top_k`` strongest keypoints inside the mask. Binary
    descriptors (ORB, AKAZE) become 0/1 float vectors so the same K-Means applies."""

    precision = "float32"

    def __init__(self, name: str, top_k: int = 1024) -> None:
        self.name = self.engine_name = name
        self.top_k = top_k
        self.identity = f"opencv{cv2.__version__}"
        if name == "sift":
            self.detector, self.descriptor_dim = cv2.SIFT_create(nfeatures=top_k), 128
        elif name == "orb":
            self.detector, self.descriptor_dim = cv2.ORB_create(nfeatures=top_k), 256
        elif name == "akaze":
            if not hasattr(cv2, "AKAZE_create"):
                raise RetrievalError(
                    f"akaze is not in this OpenCV ({cv2.__version__}): OpenCV 5 moved it to "
                    "opencv-contrib-python-headless; install that instead of opencv-python-headless to use it"
                )
            self.detector = cv2.AKAZE_create()
            self.descriptor_dim = 8 * self.detector.descriptorSize()
        else:
            raise RetrievalError(f"unknown OpenCV method {name!r}; choose from {', '.join(OPENCV_METHODS)}")

    @property
    def config(self) -> str:
        return f"k{self.top_k}-{self.identity}"

    def with_top_k(self, top_k: int) -> OpenCVMethod:
        return self if top_k == self.top_k else OpenCVMethod(self.name, top_k)

    def extract(self, image: np.ndarray, mask: np.ndarray | None) -> Features:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        if gray.dtype != np.uint8:
            gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        size = gray.shape[:2]
        mask_u8 = None if mask is None else mask.astype(np.uint8) * 255
        keypoints, descriptors = self.detector.detectAndCompute(gray, mask_u8)
        if descriptors is None or not keypoints:
            return Features.empty(size, self.descriptor_dim)
        responses = np.array([k.response for k in keypoints], np.float32)
        order = np.argsort(-responses, kind="stable")[: self.top_k]
        descriptors = descriptors[order]
        if descriptors.dtype == np.uint8 and self.name != "sift":
            descriptors = np.unpackbits(descriptors, axis=1)
        xy = np.array([keypoints[i].pt for i in order], np.float32).reshape(-1, 2)
        return Features(xy, responses[order], descriptors.astype(np.float32), size)
