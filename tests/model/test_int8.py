"""DALF on OpenVINO: int8's features of the same kind, cached quantised models, the int8
HardNet beside float32's keypoints, float32 on OpenVINO as float32; "auto" never picks int8
(its backbone moves the keypoints and loses accuracy on whole photos: docs/speed.md)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from dalf_model import DALFError, load_dalf
from dalf_model import openvino_runtime
from dalf_model.extractor import PRECISIONS, resolve_precision
from dalf_model.image_io import load_image
from dalf_retrieval.rerank import match_evidence

from ..conftest import SHARED, require

pytestmark = pytest.mark.skipif(not openvino_runtime.openvino_available(), reason="OpenVINO and NNCF are not installed (pip install -e '.[openvino]')")


@pytest.fixture(scope="session")
def kanagawa():
    return [load_image(require(SHARED / "data" / "real" / f"kanagawa_{n}.png")) for n in (1, 2)]


def _near(a: np.ndarray, b: np.ndarray, pixels: float = 1.5) -> float:
    """Share of a's keypoints with one of b's within ``pixels``."""
    distances = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float((distances.min(1) <= pixels).mean())


def test_int8_finds_most_of_float32s_keypoints_and_as_many_verified_matches(int8_extractor, extractor, kanagawa):
    exact = [extractor.extract(image) for image in kanagawa]
    fast = [int8_extractor.extract(image) for image in kanagawa]
    for e, f in zip(exact, fast):
        assert len(f) == len(e) == 1024 and f.descriptors.shape == (1024, 128)
        assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-4)
        assert _near(e.keypoints, f.keypoints) > 0.5  # the heat map moves by quantisation: ranks near the cut change
    verified_exact = match_evidence(*exact).verified
    assert match_evidence(*fast).verified >= 0.8 * verified_exact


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
    assert {p.name for p in (kept / "int8").iterdir()} == {"dense.xml", "dense.bin", "hardnet.xml", "hardnet.bin"}

    def refuse(*args, **kwargs):
        raise AssertionError("quantised again")

    monkeypatch.setattr("nncf.quantize", refuse)
    again = load_dalf(weights_path, precision="int8")
    assert np.array_equal(int8_extractor.extract(photo).descriptors, again.extract(photo).descriptors)


def test_int8_without_openvino_says_what_to_install(weights_path, monkeypatch):
    monkeypatch.setattr(openvino_runtime, "openvino_available", lambda: False)
    with pytest.raises(DALFError, match="OpenVINO and NNCF"):
        load_dalf(weights_path, precision="int8")


def test_auto_never_picks_int8(weights_path, tuning_file):
    chosen = resolve_precision("auto")
    assert chosen in PRECISIONS and chosen != "int8"
    assert load_dalf(weights_path, precision="auto").precision == chosen


def test_int8_hardnet_keeps_float32s_keypoints_and_nearly_its_descriptors(int8_hardnet_extractor, extractor, photo, kanagawa):
    exact, fast = extractor.extract(photo), int8_hardnet_extractor.extract(photo)
    assert len(fast) == len(exact) == 1024
    # OpenVINO's float32 rounds otherwise, which only reorders exact ties: a photograph has
    # few (all 1,024 are the same here), flat print areas many (Kanagawa's keep ~60%)
    same = np.argwhere((exact.keypoints[:, None, :] == fast.keypoints[None, :, :]).all(axis=2))
    assert len(same) > 0.97 * len(exact)
    cosine = (exact.descriptors[same[:, 0]] * fast.descriptors[same[:, 1]]).sum(axis=1)
    assert np.median(cosine) > 0.99  # only the HardNet's half of each descriptor is quantised
    # the Kanagawa pair (flat print, its keypoints partly other ties): 179 verified matches against 215 here
    verified_exact = match_evidence(*(extractor.extract(image) for image in kanagawa)).verified
    assert match_evidence(*(int8_hardnet_extractor.extract(image) for image in kanagawa)).verified >= 0.6 * verified_exact


def test_float32_on_openvino_is_float32_up_to_rounding(weights_path, session_cache, extractor, photo, monkeypatch):
    monkeypatch.setenv("DALF_CACHE_DIR", str(session_cache))
    exact, other = extractor.extract(photo), load_dalf(weights_path, precision="float32-openvino").extract(photo)
    same = np.argwhere((exact.keypoints[:, None, :] == other.keypoints[None, :, :]).all(axis=2))
    assert len(other) == 1024 and len(same) > 0.97 * len(exact)
    cosine = (exact.descriptors[same[:, 0]] * other.descriptors[same[:, 1]]).sum(axis=1)
    assert cosine.min() > 0.9999


def test_int8_extracts_in_several_threads_at_once(int8_extractor, kanagawa):
    from concurrent.futures import ThreadPoolExecutor

    alone = [int8_extractor.extract(image).descriptors for image in kanagawa]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda image: int8_extractor.extract(image).descriptors, kanagawa * 4))
    assert all(np.array_equal(t, alone[i % 2]) for i, t in enumerate(together))


def test_the_int8_hardnet_keeps_its_first_and_radial_convolutions_in_float32(int8_hardnet_extractor):
    import openvino as ov

    (kept,) = [p for p in (Path(os.environ["DALF_CACHE_DIR"]) / "openvino").iterdir() if not p.name.startswith(".")]
    model = ov.Core().read_model(kept / "int8-hardnet" / "hardnet.xml")
    convolutions = [op for op in model.get_ordered_ops() if op.get_type_name() == "Convolution"]
    weights = [op.input_value(1).get_node() for op in convolutions]  # int8 ones: an i8 constant, converted and scaled
    quantised = [w.get_type_name() == "Multiply" and "int8" in str(w.input_value(0).get_node().input_value(0).get_element_type()) for w in weights]
    assert quantised == [False] + [True] * 5 + [False] * 4  # the first and the four after the angle pooling stay float32
