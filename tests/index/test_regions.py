"""The first stage of whole photos: the windows searched besides the photo, the shortlist taken
from their rankings in turn, and the engine using it for photos without a mask only."""

from __future__ import annotations

import numpy as np

from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.index.regions import MIN_KEYPOINTS, interleaved, region_masks
from dalf_retrieval.samples import make_sample_collection
from fake_method import FakeMethod


def test_nine_overlapping_windows_and_none_too_sparse():
    ys, xs = np.mgrid[0:400:10, 0:600:10]
    keypoints = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)  # a keypoint every 10 px of a 600 x 400 photo
    masks = region_masks(keypoints, (400, 600))
    assert len(masks) == 9 and all(m.sum() == 30 * 20 for m in masks)  # each half the width and height
    corner = masks[0]
    assert keypoints[corner, 0].max() < 300 and keypoints[corner, 1].max() < 200
    assert masks[4][np.flatnonzero((keypoints == [300, 200]).all(1))[0]]  # the centre window holds the centre
    few = keypoints[(keypoints[:, 0] < 100) & (keypoints[:, 1] < 100)][: MIN_KEYPOINTS - 1]
    assert region_masks(few, (400, 600)) == []


def test_the_shortlist_takes_each_ranking_in_turn_with_its_best_score():
    photo = [(1, 0.5), (2, 0.4), (3, 0.3)]
    window = [(7, 0.9), (1, 0.8), (8, 0.2)]
    assert interleaved([photo, window], 4) == [(1, 0.8), (7, 0.9), (2, 0.4), (3, 0.3)]
    assert interleaved([photo, window], 10) == [(1, 0.8), (7, 0.9), (2, 0.4), (3, 0.3), (8, 0.2)]
    assert interleaved([[], photo], 2) == [(1, 0.5), (2, 0.4)]


def test_whole_photos_are_shortlisted_by_their_regions_and_masked_ones_not(tmp_path):
    root = tmp_path / "db"
    make_sample_collection(root, objects_per_photo=2, views=2)
    with RetrievalEngine.create(tmp_path / "idx", IndexConfig(method="fake", vocab_size=20, sample=2000, links=0), FakeMethod()) as engine:
        engine.index_folder(root)
        stage = engine.parts().first_stage
        photo = root / "china_0" / "view1.png"
        result = engine.query(photo, k=3, rerank=3, refine=False, trace=True)
        features = result.features

        def ranking(descriptors):
            return stage.search(stage.encode_query(descriptors), 3, {})

        expected = interleaved([ranking(features.descriptors)] + [ranking(features.descriptors[m])
                                                                  for m in region_masks(features.keypoints, features.image_size)], 3)
        assert result.trace.stages[0][1][:3] == [i for i, _ in expected]
        plain = engine.query(photo, k=3, rerank=3, refine=False, trace=True, regions=False)
        assert plain.trace.stages[0][1][:3] == [i for i, _ in ranking(features.descriptors)] != [i for i, _ in expected]
        mask = np.zeros(features.image_size, np.uint8)
        mask[20:-20, 20:-20] = 255
        masked = engine.query(photo, k=3, rerank=3, trace=True, mask=mask)
        assert masked.trace.stages[0][1][:3] == [i for i, _ in ranking(masked.features.descriptors)]
