"""DALF on OpenVINO: int8's features near float32's, cached quantised models, the int8
HardNet beside float32's keypoints, float32 on OpenVINO as float32, and which operations the
int8 recipes keep in float32 (docs/speed.md)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from dalf_model import DALFError, load_dalf
from dalf_model import openvino_runtime
from dalf_model.precisions import resolve_precision
from dalf_model.image_io import load_image
from dalf_model.tuning import AUTO_PRECISIONS
from dalf_retrieval.rerank import match_evidence

from ..conftest import SHARED, require

pytestmark = pytest.mark.skipif(not openvino_runtime.openvino_available(), reason="OpenVINO and NNCF are not installed (pip install -e '.[openvino]')")


@pytest.fixture(scope="session")
def kanagawa():
    return [load_image(require(SHARED / "data" / "real" / f"kanagawa_{n}.png")) for n in (1, 2)]


@pytest.fixture(scope="session")
def bag_frames() -> list[np.ndarray]:
    """Frames 0, 60 and 120 of the bag being deformed (RGB)."""
    video = cv2.VideoCapture(str(require(SHARED / "data" / "real" / "deform_bag.mp4")))
    frames = []
    for index in range(121):
        ok, frame = video.read()
        assert ok, "deform_bag.mp4 ended early"
        if index % 60 == 0:
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    video.release()
    return frames


@pytest.fixture(scope="session")
def float32_photo(extractor, photo):
    """float32's features of ``photo``, which three comparisons below start from."""
    return extractor.extract(photo)


def _near(a: np.ndarray, b: np.ndarray, pixels: float = 1.5) -> float:
    """Share of a's keypoints with one of b's within ``pixels``."""
    distances = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float((distances.min(1) <= pixels).mean())


def test_int8_finds_nearly_float32s_keypoints_and_as_many_verified_matches(int8_extractor, extractor, float32_photo, photo, bag_frames):
    exact, fast = float32_photo, int8_extractor.extract(photo)
    assert len(fast) == len(exact) == 1024 and fast.descriptors.shape == (1024, 128)
    assert np.allclose(np.linalg.norm(fast.descriptors, axis=1), 1, atol=1e-4)
    assert _near(exact.keypoints, fast.keypoints) > 0.9  # the heat map's path stays float32 (98% here)
    # the deforming bag, frame 0 against frames 60 and 120: 1,003 verified matches in float32, 987 in int8
    def verified(method):
        first, *others = [method.extract(frame) for frame in bag_frames]
        return sum(match_evidence(first, other).verified for other in others)
    assert verified(int8_extractor) >= 0.9 * verified(extractor)


def test_int8_takes_any_image_size_and_masks(int8_extractor, photo):
    odd = photo[:333, :517]
    features = int8_extractor.extract(odd)
    assert len(features) > 100 and features.image_size == (333, 517)
    assert (features.keypoints < [517, 333]).all()
    mask = np.zeros(odd.shape[:2], np.uint8)
    mask[:, :200] = 255
    inside = int8_extractor.extract(odd, mask=mask)
    assert len(inside) > 0 and (inside.keypoints[:, 0] < 200).all()


def test_quantised_models_are_cached_and_read_back(int8_extractor, weights_path, monkeypatch, photo):
    assert os.environ.get("OPENVINO_TELEMETRY_OPTOUT") == "1"  # OpenVINO's usage reports stay off
    (kept,) = [p for p in (Path(os.environ["DALF_CACHE_DIR"]) / "openvino").iterdir() if not p.name.startswith(".")]
    assert {"dense-int8", "hardnet-int8"} <= {p.name for p in kept.iterdir()}  # one model per network and precision
    assert {p.name for p in (kept / "hardnet-int8").iterdir()} == {"model.xml", "model.bin"}

    def refuse(*args, **kwargs):
        raise AssertionError("quantised again")

    monkeypatch.setattr("nncf.quantize", refuse)
    again = load_dalf(weights_path, precision="int8")
    assert np.array_equal(int8_extractor.extract(photo).descriptors, again.extract(photo).descriptors)
    load_dalf(weights_path, precision="int8-hardnet")  # int8's HardNet and the float32 backbone: nothing to quantise


def test_int8_without_openvino_says_what_to_install(weights_path, monkeypatch):
    monkeypatch.setattr(openvino_runtime, "openvino_available", lambda: False)
    with pytest.raises(DALFError, match="OpenVINO and NNCF"):
        load_dalf(weights_path, precision="int8")


def test_auto_picks_one_of_the_precisions_as_accurate_as_float32(weights_path, tuning_file):
    chosen = resolve_precision("auto")
    assert chosen in AUTO_PRECISIONS
    assert load_dalf(weights_path, precision="auto").precision == chosen


def test_int8_hardnet_keeps_float32s_keypoints_and_nearly_its_descriptors(int8_hardnet_extractor, extractor, float32_photo, photo, kanagawa):
    exact, fast = float32_photo, int8_hardnet_extractor.extract(photo)
    assert len(fast) == len(exact) == 1024
    # OpenVINO's float32 rounds otherwise, which only reorders exact ties: a photograph has
    # few (all 1,024 are the same here), flat print areas many (Kanagawa's keep ~60%)
    same = np.argwhere((exact.keypoints[:, None, :] == fast.keypoints[None, :, :]).all(axis=2))
    assert len(same) > 0.97 * len(exact)
    cosine = (exact.descriptors[same[:, 0]] * fast.descriptors[same[:, 1]]).sum(axis=1)
    assert np.median(cosine) > 0.99  # only the HardNet's half of each descriptor is quantised
    # the Kanagawa pair (flat print, its keypoints partly other ties): 180 verified matches against 215 here
    verified_exact = match_evidence(*(extractor.extract(image) for image in kanagawa)).verified
    assert match_evidence(*(int8_hardnet_extractor.extract(image) for image in kanagawa)).verified >= 0.6 * verified_exact


def test_float32_on_openvino_is_float32_up_to_rounding(weights_path, session_cache, float32_photo, photo, monkeypatch):
    monkeypatch.setenv("DALF_CACHE_DIR", str(session_cache))
    exact, other = float32_photo, load_dalf(weights_path, precision="float32-openvino").extract(photo)
    same = np.argwhere((exact.keypoints[:, None, :] == other.keypoints[None, :, :]).all(axis=2))
    assert len(other) == 1024 and len(same) > 0.97 * len(exact)
    cosine = (exact.descriptors[same[:, 0]] * other.descriptors[same[:, 1]]).sum(axis=1)
    assert cosine.min() > 0.9999


def test_int8_extracts_in_several_threads_at_once(int8_extractor, kanagawa):
    from concurrent.futures import ThreadPoolExecutor

    alone = [int8_extractor.extract(image).descriptors for image in kanagawa]
    with ThreadPoolExecutor(4) as pool:  # four calls at once, two on each image
        together = list(pool.map(lambda image: int8_extractor.extract(image).descriptors, kanagawa * 2))
    assert all(np.array_equal(t, alone[i % 2]) for i, t in enumerate(together))


def _cached_ir(precision: str, network: str):
    import openvino as ov

    (kept,) = [p for p in (Path(os.environ["DALF_CACHE_DIR"]) / "openvino").iterdir() if not p.name.startswith(".")]
    return ov.Core().read_model(kept / f"{network}-{precision}" / "model.xml")


def _int8_convolutions(model) -> list[bool]:
    """Per convolution in order, whether its weights are int8 (an i8 constant, converted and scaled)."""
    weights = [op.input_value(1).get_node() for op in model.get_ordered_ops() if op.get_type_name() == "Convolution"]
    return [w.get_type_name() == "Multiply" and "int8" in str(w.input_value(0).get_node().input_value(0).get_element_type()) for w in weights]


def _quantised_inputs_of(model) -> set[str]:
    """The kinds of operation that read a quantised (FakeQuantize) tensor."""
    return {target.get_node().get_type_name() for op in model.get_ordered_ops() if op.get_type_name() == "FakeQuantize"
            for target in op.output(0).get_target_inputs()}


def test_the_int8_hardnet_keeps_its_first_and_radial_convolutions_in_float32(int8_hardnet_extractor):
    model = _cached_ir("int8", "hardnet")
    assert _int8_convolutions(model) == [False] + [True] * 5 + [False] * 4  # the first and the four after the angle pooling stay float32
    assert _quantised_inputs_of(model) <= {"Convolution", "Concat"}  # the patches and the pooled features are not rounded to int8


def test_the_int8_backbone_keeps_the_heat_maps_path_in_float32(int8_extractor):
    model = _cached_ir("int8", "dense")
    assert _int8_convolutions(model) == [False] + [True] * 13 + [False] * 2  # the first and the heat map's head stay float32
    assert _quantised_inputs_of(model) <= {"Convolution", "Concat", "MaxPool"}  # the image and the upsamplings are not rounded to int8
