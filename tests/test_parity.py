"""The extractor against the reference implementation's stored outputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import REFERENCE_DIR, require
from dalf_model.image_io import to_gray_tensor
from dalf_model.network import detect

REFERENCES = ["astronaut_301x419", "bag_frame100", "kanagawa_1", "kanagawa_2"]


@pytest.fixture(scope="module", params=REFERENCES)
def reference(request):
    return dict(np.load(require(REFERENCE_DIR / f"{request.param}.npz")))


def test_keypoints_scores_descriptors_match(extractor, reference):
    features = extractor.extract(reference["image"], top_k=int(reference["top_k"]))
    np.testing.assert_array_equal(features.keypoints, reference["xy"].astype(np.float32))
    np.testing.assert_allclose(features.scores, reference["score"], rtol=1e-3)
    cosine = (features.descriptors * reference["desc"]).sum(axis=1)
    assert cosine.min() > 0.9999


@torch.inference_mode()
def test_polar_patches_and_descriptor_halves_match(extractor, reference):
    network = extractor.network
    gray = to_gray_tensor(reference["image"])
    dense = network.dense(gray)
    np.testing.assert_allclose(dense.heatmap[0, 0].numpy(), reference["heatmap"], rtol=1e-3, atol=1e-3)
    keypoints, _ = detect(dense.heatmap[0, 0], int(reference["top_k"]), float(reference["threshold"]))
    sparse = network.describe(gray, dense, keypoints)
    np.testing.assert_allclose(sparse.patches[:16].numpy(), reference["patches_first16"], atol=1e-3)
    np.testing.assert_allclose(sparse.invariant.numpy(), reference["desc_invariant_raw"], atol=1e-3, rtol=1e-3)
    np.testing.assert_allclose(sparse.distinct.numpy(), reference["desc_distinct_raw"], atol=1e-3, rtol=1e-3)


def test_fast_mode_stays_close(fast_extractor, reference):
    """bfloat16 mode: >= 95% of the reference keypoints, descriptors at cosine > 0.995.

    Keypoints whose reference score is shared exactly with another keypoint (flat, blank
    background next to the image border) are excluded: which of an exact tie survives the
    top-k cut is decided by float rounding, not by the image.
    """
    features = fast_extractor.extract(reference["image"], top_k=int(reference["top_k"]))
    found = {tuple(p): i for i, p in enumerate(features.keypoints.astype(int))}
    values, counts = np.unique(reference["score"], return_counts=True)
    tied = np.isin(reference["score"], values[counts > 1])
    matched = [(found[tuple(p)], j) for j, p in enumerate(reference["xy"]) if tuple(p) in found]
    ours, theirs = np.array(matched).T
    recall = np.isin(np.arange(len(reference["xy"])), theirs)[~tied].mean()
    assert recall >= 0.95
    cosine = (features.descriptors[ours] * reference["desc"][theirs]).sum(axis=1)
    assert cosine.min() > 0.995
