"""Feature methods: every one returns Features inside the mask, by score, at most top_k."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dalf_model.image_io import load_image, load_mask
from dalf_retrieval.errors import RetrievalError
from dalf_retrieval.methods import DALFMethod, OpenCVMethod, make_method


@pytest.mark.parametrize("name", ["sift", "orb", "dalf"])
def test_methods_respect_masks_and_top_k(tiny_dataset, name, extractor):
    path = next(tiny_dataset.rglob("view00.png"))
    rgb = load_image(path)
    mask = load_mask(path.with_name("view00.mask.png"), rgb.shape[:2])
    method = DALFMethod(extractor, top_k=50) if name == "dalf" else make_method(name, top_k=50)
    features = method.extract(rgb, mask)
    assert 0 < len(features) <= 50 and features.image_size == rgb.shape[:2]
    assert features.descriptors.shape == (len(features), method.descriptor_dim)
    assert np.all(np.diff(features.scores) <= 0)
    x, y = np.round(features.keypoints).astype(int).T
    assert mask[np.clip(y, 0, rgb.shape[0] - 1), np.clip(x, 0, rgb.shape[1] - 1)].mean() > 0.9
    empty = method.extract(rgb, mask * False)
    assert len(empty) == 0 and empty.descriptors.shape == (0, method.descriptor_dim)


def test_names_and_configs(extractor):
    dalf = DALFMethod(extractor, top_k=100)
    assert (dalf.name, dalf.engine_name, dalf.precision) == ("dalf", "dalf", "float32")
    assert dalf.identity == extractor.weights_sha256 and "k100" in dalf.config
    orb = make_method("orb", top_k=10)
    assert orb.engine_name == "orb" and orb.identity == f"opencv{cv2.__version__}" and orb.config.startswith("k10-")


def test_unknown_and_unavailable_methods():
    with pytest.raises(RetrievalError, match="unknown method 'surf'"):
        make_method("surf")
    if not hasattr(cv2, "AKAZE_create"):
        with pytest.raises(RetrievalError, match="opencv-contrib-python-headless"):
            OpenCVMethod("akaze")
