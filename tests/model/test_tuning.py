"""The per-machine HardNet tuning: measured once, cached, and never slower than float32."""

from __future__ import annotations

import json

import pytest

from dalf_model import tuning
from dalf_model.extractor import resolve_precision
from dalf_model.tuning import HardNetPlan, Tuning


@pytest.fixture
def fresh_memo(monkeypatch):
    monkeypatch.setattr(tuning, "_memo", {})


def fake_tuning(float32_seconds: float, bfloat16_seconds: float | None) -> Tuning:
    plans = {"float32": HardNetPlan("float32", 64, False, float32_seconds)}
    if bfloat16_seconds is not None:
        plans["bfloat16"] = HardNetPlan("bfloat16", 128, True, bfloat16_seconds)
    return Tuning(tuning.cpu_info().fingerprint(), plans)


def test_measure_finds_a_plan_per_native_precision():
    measured = tuning.measure()
    expected = {"float32", "bfloat16"} if tuning.bfloat16_supported() else {"float32"}
    assert set(measured.plans) == expected
    for name, plan in measured.plans.items():
        assert plan.precision == name and plan.patch_batch in tuning.PATCH_BATCHES and plan.seconds_per_1024 > 0


@pytest.mark.parametrize("bf16_seconds, expected", [(0.1, "bfloat16"), (0.5, "float32"), (None, "float32")])
def test_auto_precision_is_never_slower_than_float32(monkeypatch, bf16_seconds, expected):
    monkeypatch.setattr(tuning, "machine_tuning", lambda: fake_tuning(0.3, bf16_seconds))
    monkeypatch.setattr("dalf_model.extractor.machine_tuning", tuning.machine_tuning)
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
    for content in ("{not json", json.dumps({"format": tuning.TUNING_FORMAT, "fingerprint": "other", "plans": {}})):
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
