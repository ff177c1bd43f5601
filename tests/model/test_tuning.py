"""The per-machine HardNet tuning: measured once, cached, and never slower than float32."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from dalf_model import openvino_runtime, timing, tuning
from dalf_model.precisions import resolve_precision
from dalf_model.tuning import HardNetPlan, Tuning


@pytest.fixture
def fresh_memo(monkeypatch):
    monkeypatch.setattr(tuning, "_memo", {})


def fake_tuning(float32_seconds: float, bfloat16_seconds: float | None, openvino: dict[str, float] | None = None) -> Tuning:
    plans = {"float32": HardNetPlan("float32", 64, False, float32_seconds)}
    if bfloat16_seconds is not None:
        plans["bfloat16"] = HardNetPlan("bfloat16", 128, True, bfloat16_seconds)
    return Tuning(tuning.cpu_info().fingerprint(), plans, 0.2, openvino or {})


def test_measure_finds_a_plan_per_native_precision_and_times_openvino_where_installed(tuning_file):
    """What ``measure`` found, as the session's ``tuning_file`` kept it (measuring takes half
    a minute: the fixture does it once for every test that runs the network)."""
    measured = tuning._load(tuning_file, tuning.cpu_info().fingerprint())
    assert measured is not None
    expected = {"float32", "bfloat16"} if tuning.bfloat16_supported() else {"float32"}
    assert set(measured.plans) == expected
    for name, plan in measured.plans.items():
        assert plan.precision == name and plan.patch_batch in tuning.PATCH_BATCHES and plan.seconds_per_1024 > 0
    assert measured.backbone_seconds > 0
    assert set(measured.openvino_seconds) == (set(openvino_runtime.NETWORKS_OF) if tuning.openvino_available() else set())
    assert all(seconds > 0 for seconds in measured.network_seconds().values())


@pytest.mark.parametrize("bf16_seconds, openvino, expected", [
    (0.1, {}, "bfloat16"), (0.5, {}, "float32"), (None, {}, "float32"),
    (None, {"float32-openvino": 0.4}, "float32-openvino"), (None, {"float32-openvino": 0.6}, "float32"),
    (0.1, {"float32-openvino": 0.4}, "bfloat16"),  # 0.2 + 0.1 for bfloat16's backbone and HardNet
    (None, {"int8-hardnet": 0.3, "float32-openvino": 0.4}, "int8-hardnet"),
    (None, {"int8": 0.25, "int8-hardnet": 0.3, "float32-openvino": 0.4}, "int8-hardnet"),  # int8: by name only
    (None, {"int8": 0.25, "float32-openvino": 0.4}, "float32-openvino"),
    (None, {"int8": 0.6, "int8-hardnet": 0.6, "float32-openvino": 0.6}, "float32"),
])
def test_auto_precision_is_the_fastest_accurate_one(monkeypatch, bf16_seconds, openvino, expected):
    monkeypatch.setattr(tuning, "machine_tuning", lambda: fake_tuning(0.3, bf16_seconds, openvino))
    assert resolve_precision("auto") == expected


def test_bfloat16_without_native_kernels_borrows_the_float32_plan():
    plan = fake_tuning(0.3, None).plan("bfloat16")
    assert (plan.precision, plan.patch_batch, plan.channels_last) == ("bfloat16", 64, False)


def test_measured_once_then_read_from_the_cache(fresh_memo, monkeypatch, tmp_path):
    monkeypatch.setenv("DALF_CACHE_DIR", str(tmp_path))
    calls = []
    monkeypatch.setattr(tuning, "measure", lambda: calls.append(1) or fake_tuning(0.3, 0.1))
    first = tuning.machine_tuning()
    assert calls == [1] and first.plans["bfloat16"].patch_batch == 128
    (cached,) = tmp_path.glob("tuning-*.json")
    assert json.loads(cached.read_text())["plans"]["float32"]["patch_batch"] == 64

    monkeypatch.setattr(tuning, "_memo", {})  # a new process: the file answers
    assert tuning.machine_tuning().plans == first.plans and calls == [1]


def test_unreadable_or_foreign_cache_is_measured_again(fresh_memo, monkeypatch, tmp_path):
    monkeypatch.setenv("DALF_CACHE_DIR", str(tmp_path))
    path = tuning._cache_path(tuning.cpu_info().fingerprint())
    monkeypatch.setattr(tuning, "measure", lambda: fake_tuning(0.3, None))
    foreign = {"format": tuning.TUNING_FORMAT, "fingerprint": "other", "runtimes": tuning.runtime_versions(), "plans": {}}
    stale = {**foreign, "fingerprint": tuning.cpu_info().fingerprint(), "runtimes": "another-openvino"}
    for content in ("{not json", json.dumps(foreign), json.dumps(stale)):
        path.write_text(content)
        monkeypatch.setattr(tuning, "_memo", {})
        assert set(tuning.machine_tuning().plans) == {"float32"}
    assert json.loads(path.read_text())["fingerprint"] == tuning.cpu_info().fingerprint()


def test_unwritable_cache_still_works(fresh_memo, monkeypatch, tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("DALF_CACHE_DIR", str(blocker / "cache"))  # a directory under a file
    monkeypatch.setattr(tuning, "measure", lambda: fake_tuning(0.3, None))
    assert tuning.machine_tuning().fastest_precision() == "float32"
    assert "could not keep the CPU tuning" in caplog.text


def test_auto_picks_on_openvino_open_as_float32_without_openvino(monkeypatch):
    from dalf_model.precisions import runnable_precision, same_features

    assert same_features("float32-openvino", "float32") and not same_features("int8-hardnet", "float32")
    monkeypatch.setattr("dalf_model.openvino_runtime.openvino_available", lambda: True)
    assert runnable_precision("float32-openvino") == "float32-openvino"
    monkeypatch.setattr("dalf_model.openvino_runtime.openvino_available", lambda: False)
    assert runnable_precision("float32-openvino") == "float32"  # an index built with it still opens
    assert runnable_precision("int8-hardnet") == "float32"  # auto's picks too: float32's keypoints, descriptors near
    assert runnable_precision("int8") == "float32"  # nearly float32's keypoints, descriptors near


def test_fastest_seconds_warms_up_once_then_keeps_each_candidates_minimum(monkeypatch):
    clock = iter([0.0, 5.0, 10.0, 13.0, 20.0, 21.0, 30.0, 32.0, 40.0, 44.0, 50.0, 51.5])
    monkeypatch.setattr(timing, "time", SimpleNamespace(perf_counter=lambda: next(clock)))
    calls = []
    seconds = timing.fastest_seconds({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, rounds=2)
    # round 0 (a 5 s, b 3 s) only warms up; then a takes 1 and 4 s, b 2 and 1.5 s
    assert calls == ["a", "b"] * 3
    assert seconds == {"a": 1.0, "b": 1.5}
