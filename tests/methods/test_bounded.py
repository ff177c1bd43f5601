"""Bounded work per image: downscaled extraction, the pixel limit, failures recorded as skips."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dalf_model import Features
from dalf_model import image_io
from dalf_model.errors import ImageError
from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.methods import bounded_features, make_method
from dalf_retrieval.samples import make_sample_collection


class Recording:
    """A feature method that remembers the size it was given and returns its corners."""

    name = engine_name = "sift"
    precision, top_k, descriptor_dim, identity, config = "float32", 10, 128, "test", "test"

    def __init__(self) -> None:
        self.seen: list[tuple[int, int]] = []

    def extract(self, image, mask):
        height, width = image.shape[:2]
        self.seen.append((height, width))
        corners = np.array([[0, 0], [width - 1, height - 1]], np.float32)
        return Features(corners, np.ones(2, np.float32), np.eye(2, 128, dtype=np.float32), (height, width))


def test_large_images_are_extracted_downscaled_with_keypoints_in_original_pixels():
    method, image = Recording(), np.zeros((1500, 4000, 3), np.uint8)
    features = bounded_features(method, image, None, max_side=1000)
    assert method.seen == [(375, 1000)] and features.image_size == (1500, 4000)
    assert np.allclose(features.keypoints, [[1.5, 1.5], [3997.5, 1497.5]])  # pixel centres mapped back
    mask = np.zeros((1500, 4000), bool)
    mask[:, :2000] = True
    bounded_features(method, image, mask, max_side=1000)
    assert method.seen[-1] == (375, 1000)
    assert bounded_features(method, image, None, max_side=0).image_size == (1500, 4000) and method.seen[-1] == (1500, 4000)


def test_sift_on_a_downscaled_photo_keeps_its_keypoints_on_the_photo(tmp_path):
    paths = make_sample_collection(tmp_path, 1, 1, (256, 192))
    small = image_io.read_image(paths[0])
    big = cv2.resize(small, (2048, 1536), interpolation=cv2.INTER_CUBIC)
    features = bounded_features(make_method("sift"), big, None, max_side=256)
    assert len(features) > 20 and features.image_size == (1536, 2048)
    assert features.keypoints[:, 0].max() > 1024 and (features.keypoints >= -1).all()
    assert (features.keypoints[:, 0] <= 2048).all() and (features.keypoints[:, 1] <= 1536).all()


def test_the_pixel_limit_is_checked_before_decoding(tmp_path, monkeypatch):
    path = tmp_path / "wide.png"
    cv2.imwrite(str(path), np.zeros((100, 300, 3), np.uint8))
    monkeypatch.setattr(image_io, "MAX_PIXELS", 20_000)
    monkeypatch.setattr(image_io, "_decode", lambda *a: pytest.fail("decoded a file over the limit"))
    with pytest.raises(ImageError, match="300 x 100 pixels is more than the 20,000"):
        image_io.read_image(path)


def test_a_failing_image_is_skipped_and_the_run_goes_on(tmp_path, monkeypatch):
    root = tmp_path / "db"
    paths = make_sample_collection(root, 2, 2)
    method = make_method("sift")
    extract = method.extract

    def fails_on_one(image, mask):
        if image.shape[1] == 256 and fails_on_one.calls == 1:
            fails_on_one.calls += 1
            raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 6144000000 bytes")
        fails_on_one.calls += 1
        return extract(image, mask)

    fails_on_one.calls = 0
    monkeypatch.setattr(method, "extract", fails_on_one)
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift", vocab_size=10, sample=1000), method)
    report = engine.index_folder(root)
    assert len(report.added) == len(paths) - 1 and len(report.skipped) == 1
    reason = next(iter(report.skipped.values()))
    assert reason.startswith("extraction failed (RuntimeError: DefaultCPUAllocator: can't allocate memory")
    assert [r["reason"] for r in engine.parts().store.skipped()] == [reason]
    again = engine.index_folder(root)  # the next run tries it again and finishes
    assert len(again.added) == 1 and not again.skipped
    engine.close()


def test_the_same_failure_on_image_after_image_stops_the_run_with_that_error(tmp_path, monkeypatch):
    """A torch failure on every image is the extractor's, not the images': the update stops
    with it (the CLI exits non-zero) instead of reporting every image as skipped; the images
    extracted before are kept, and a run after the fault is mended indexes the rest."""
    from typer.testing import CliRunner

    from dalf_retrieval.cli import app
    from dalf_retrieval.ingest import FAULTS_IN_A_ROW, ExtractionFault

    root = tmp_path / "db"
    paths = make_sample_collection(root, 3, 3)
    method = make_method("sift")
    extract = method.extract

    def broken_after_two(image, mask):
        broken_after_two.calls += 1
        if broken_after_two.calls > 2:
            raise RuntimeError("could not create a primitive descriptor for a convolution")
        return extract(image, mask)

    broken_after_two.calls = 0
    monkeypatch.setattr(method, "extract", broken_after_two)
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift", vocab_size=10, sample=1000), method)
    with pytest.raises(ExtractionFault, match=f"{FAULTS_IN_A_ROW} images in a row .* RuntimeError: could not create a primitive"):
        engine.index_folder(root)
    assert engine.parts().store.totals()[0] == 2  # the two extracted before are kept
    monkeypatch.setattr(method, "extract", extract)
    again = engine.index_folder(root)
    assert len(again.added) == len(paths) - 2 and not again.skipped
    engine.close()

    monkeypatch.setattr("dalf_retrieval.methods.opencv.OpenCVMethod.extract", lambda self, image, mask: broken_after_two(image, mask))
    broken_after_two.calls = 10
    result = CliRunner().invoke(app, ["index", str(root), "--index-dir", str(tmp_path / "other"), "--method", "sift",
                                      "--vocab-size", "10", "--sample", "1000", "-q"])
    assert result.exit_code == 1 and "images in a row with the same error" in result.output, result.output


def test_an_index_records_its_maximum_side(tmp_path):
    root = tmp_path / "db"
    make_sample_collection(root, 1, 2, (640, 480))
    engine = RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="sift", vocab_size=10, sample=1000, max_side=320))
    engine.index_folder(root)
    rows = engine.parts().store.images()
    assert {(r["width"], r["height"]) for r in rows} == {(640, 480)}  # the original's size
    _, stored = engine.stored(rows[0]["id"])
    assert stored.keypoints[:, 0].max() > 320  # keypoints in original pixels
    assert engine.parts().store.info()["max_side"] == "320"
    engine.close()
    with pytest.raises(Exception, match="max_side must be 0"):
        RetrievalEngine.create(tmp_path / "other", IndexConfig(method="sift", max_side=10))


class MaskRecording(Recording):
    """Remembers the mask it was given."""

    def extract(self, image, mask):
        self.mask = mask
        return super().extract(image, mask)


def test_border_margin_is_a_mask_at_the_extracted_size():
    method, image = MaskRecording(), np.zeros((1200, 1600, 3), np.uint8)
    bounded_features(method, image, None, max_side=800, border_margin=16)
    assert method.mask.shape == (600, 800)
    assert not method.mask[:16].any() and not method.mask[:, -16:].any() and method.mask[16:-16, 16:-16].all()
    object_mask = np.zeros((1200, 1600), bool)
    object_mask[:, :800] = True
    bounded_features(method, image, object_mask, max_side=800, border_margin=16)
    assert method.mask[100, 100] and not method.mask[100, 500] and not method.mask[100, 5]
    bounded_features(method, image, None, max_side=0, border_margin=0)
    assert method.mask is None  # no margin, no mask: the method's own output


def test_an_index_holds_no_keypoint_within_the_border_margin(tmp_path, extractor):
    """DALF fires along the border (a flat gray picture: every keypoint on rows 1 and 238);
    a new index drops those, an index built with border_margin=0 keeps them."""
    gray = np.full((240, 320, 3), 128, np.uint8)
    assert len(extractor.extract(gray)) > 100
    photos = make_sample_collection(tmp_path / "photos", objects_per_photo=1, views=2)
    with RetrievalEngine.create(tmp_path / "idx", IndexConfig(vocab_size=20, sample=1500), extractor) as engine:
        engine.add(photos, root=tmp_path / "photos")
        assert engine.config.border_margin == 16
        for image in engine.images():
            keypoints = engine.stored(image.id)[1].keypoints
            assert len(keypoints) > 50
            inner = (keypoints >= 16 - 0.5).all(1) & (keypoints <= np.array([image.width, image.height]) - 16 - 0.5).all(1)
            assert inner.all(), image.path
    with RetrievalEngine.create(tmp_path / "old", IndexConfig(vocab_size=20, sample=1500, border_margin=0), extractor) as engine:
        engine.add(photos, root=tmp_path / "photos")
        near = [engine.stored(i.id)[1].keypoints.min() < 16 for i in engine.images()]
        assert any(near)
    reopened = RetrievalEngine.open(tmp_path / "old")
    assert reopened.config.border_margin == 0
    reopened.close()
