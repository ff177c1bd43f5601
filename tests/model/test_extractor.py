"""Extractor behaviour: masks, empty results, sizes, input kinds and bad inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dalf_model import DALFExtractor, Features, ImageError, MaskError
from dalf_model.errors import DALFError


def test_shapes_order_and_normalisation(extractor, photo):
    features = extractor.extract(photo, top_k=300)
    assert isinstance(features, Features)
    assert features.keypoints.shape == (300, 2) and features.keypoints.dtype == np.float32
    assert features.scores.shape == (300,) and features.scores.dtype == np.float32
    assert features.descriptors.shape == (300, 128) and features.descriptors.dtype == np.float32
    assert np.all(np.diff(features.scores) <= 0)
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1.0, atol=1e-5)
    height, width = photo.shape[:2]
    assert features.image_size == (height, width)
    assert (features.keypoints >= 0).all() and (features.keypoints[:, 0] < width).all()
    assert (features.keypoints[:, 1] < height).all()


def test_mask_is_applied_before_top_k(extractor, photo):
    mask = np.zeros(photo.shape[:2], np.uint8)
    mask[100:300, 200:450] = 255
    features = extractor.extract(photo, mask=mask, top_k=200)
    assert len(features) == 200  # the region has more than 200 detections: top_k filled from it
    x, y = features.keypoints.T.astype(int)
    assert mask[y, x].all()
    unmasked = extractor.extract(photo, top_k=200)
    assert not mask[unmasked.keypoints[:, 1].astype(int), unmasked.keypoints[:, 0].astype(int)].all()


def test_mask_from_file(extractor, photo, tmp_path):
    mask = np.zeros(photo.shape[:2], np.uint8)
    mask[:, :320] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    features = extractor.extract(photo, mask=tmp_path / "m.png", top_k=100)
    assert (features.keypoints[:, 0] < 320).all()


@pytest.mark.parametrize("case", ["empty mask", "nothing above threshold", "top_k 0"])
def test_no_keypoints_gives_empty_arrays(extractor, photo, case):
    mask = np.zeros(photo.shape[:2], bool) if case == "empty mask" else None
    threshold = 1e9 if case == "nothing above threshold" else extractor.threshold
    strict = DALFExtractor(extractor.network, threshold=threshold)
    features = strict.extract(photo, mask=mask, top_k=0 if case == "top_k 0" else 1024)
    assert len(features) == 0
    assert features.keypoints.shape == (0, 2)
    assert features.scores.shape == (0,)
    assert features.descriptors.shape == (0, 128)


def test_few_keypoints_do_not_fail(extractor, photo):
    features = extractor.extract(photo, top_k=3)
    assert len(features) == 3
    keypoints, descriptors = extractor.detectAndCompute(photo, top_k=1)
    assert len(keypoints) == 1 and descriptors.shape == (1, 128)


@pytest.mark.parametrize("size", [(32, 32), (45, 77), (301, 419), (33, 200)])
def test_odd_sizes(extractor, photo, size):
    image = cv2.resize(photo, size[::-1], interpolation=cv2.INTER_AREA)
    features = extractor.extract(image)
    assert features.image_size == size
    assert features.descriptors.shape[1] == 128


def test_input_kinds_agree(extractor, photo, tmp_path):
    gray3 = np.repeat(photo.mean(axis=2, keepdims=True).round().astype(np.uint8), 3, axis=2)
    reference = extractor.extract(gray3, top_k=200)
    as_gray = extractor.extract(gray3[:, :, 0], top_k=200)
    np.testing.assert_array_equal(as_gray.keypoints, reference.keypoints)
    rgba = np.concatenate([gray3, np.full(gray3.shape[:2] + (1,), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(extractor.extract(rgba, top_k=200).keypoints, reference.keypoints)
    deep = extractor.extract(gray3.astype(np.uint16) * 257, top_k=200)
    assert np.mean(np.all(deep.keypoints == reference.keypoints, axis=1)) > 0.95
    cv2.imwrite(str(tmp_path / "g.png"), gray3)
    from_file = extractor.extract(tmp_path / "g.png", top_k=200)
    np.testing.assert_array_equal(from_file.keypoints, reference.keypoints)


def test_path_and_array_agree_for_rgb(extractor, photo, tmp_path):
    cv2.imwrite(str(tmp_path / "p.png"), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    a = extractor.extract(photo, top_k=100)
    b = extractor.extract(str(tmp_path / "p.png"), top_k=100)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_allclose(a.descriptors, b.descriptors, atol=1e-6)


def test_max_side_reports_original_coordinates(extractor, photo):
    """The one resizer (``methods.bounded``) downscales for the extractor, which has none of its own."""
    from dalf_retrieval.methods import DALFMethod, bounded_features

    features = bounded_features(DALFMethod(extractor, top_k=200), photo, max_side=320)
    height, width = photo.shape[:2]
    assert features.image_size == (height, width)
    assert features.keypoints[:, 0].max() > 320  # mapped back beyond the downscaled width
    assert (features.keypoints[:, 0] < width).all() and (features.keypoints[:, 1] < height).all()
    keypoints, _ = extractor.detectAndCompute(photo, top_k=5)
    assert keypoints[0].size == pytest.approx(64.0)  # the polar patch's diameter: the extractor resizes nothing


def test_detect_and_compute_is_opencv_shaped(extractor, photo):
    keypoints, descriptors = extractor.detectAndCompute(photo)
    assert all(isinstance(k, cv2.KeyPoint) for k in keypoints)
    assert descriptors.shape == (len(keypoints), 128)
    features = extractor.extract(photo)
    np.testing.assert_allclose([k.pt for k in keypoints], features.keypoints)
    assert keypoints[0].response == pytest.approx(float(features.scores[0]))
    matches = cv2.BFMatcher(cv2.NORM_L2).match(descriptors, descriptors)
    assert all(m.queryIdx == m.trainIdx for m in matches)


def test_extract_batch(extractor, photo):
    flipped = np.ascontiguousarray(photo[:, ::-1])
    results = extractor.extract_batch([photo, flipped], masks=[None, None], top_k=50)
    assert [len(r) for r in results] == [50, 50]
    np.testing.assert_array_equal(results[0].keypoints, extractor.extract(photo, top_k=50).keypoints)
    with pytest.raises(DALFError, match="2 images"):
        extractor.extract_batch([photo, flipped], masks=[None])


def test_bad_inputs(extractor, photo, tmp_path):
    with pytest.raises(ImageError, match="too small"):
        extractor.extract(np.zeros((20, 100, 3), np.uint8))
    with pytest.raises(MaskError, match="mask is 10 x 10 pixels but the image is 640 x 427"):
        extractor.extract(photo, mask=np.ones((10, 10), bool))
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"definitely not a png")
    with pytest.raises(ImageError, match="broken.png: not a readable image"):
        extractor.extract(bad)
    with pytest.raises(ImageError, match="missing.png: cannot read file"):
        extractor.extract(tmp_path / "missing.png")
    with pytest.raises(ImageError, match="shape"):
        extractor.extract(np.zeros((64, 64, 2), np.uint8))
    with pytest.raises(ImageError, match="dtype"):
        extractor.extract(np.zeros((64, 64), np.int64))
    with pytest.raises(ImageError, match="NaN"):
        extractor.extract(np.full((64, 64), np.nan, np.float32))
    with pytest.raises(DALFError, match="top_k"):
        extractor.extract(photo, top_k=-1)


def test_bad_configuration(extractor):
    with pytest.raises(DALFError, match="precision"):
        DALFExtractor(extractor.network, precision="int4")


def test_shrink_mask():
    from dalf_model.image_io import shrink_mask

    mask = np.ones((20, 20), bool)
    mask[10, 10] = False  # one background pixel
    shrunk = shrink_mask(mask, 2)
    assert not shrunk[8:13, 8:13].any() and shrunk[7, 10] and shrunk[10, 13]
    assert shrunk[0, 0] and shrunk[19, 19]  # the image border is not background
    assert shrink_mask(mask, 0) is mask
