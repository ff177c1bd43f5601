"""Describing the CPU: what bench-extract prints and what the tuning is keyed on."""

from __future__ import annotations

from dataclasses import replace

import torch

from dalf_model.cpu import ISA_FLAGS, cpu_info, onednn_isa


def test_summary_names_cpu_threads_and_kernels():
    info = cpu_info()
    text = info.summary()
    assert info.model in text and f"{torch.get_num_threads()} threads" in text
    assert info.aten_capability in text and "oneDNN:" in text
    assert set(info.flags) <= set(ISA_FLAGS)


def test_onednn_isa_is_read_from_its_banner():
    if torch.backends.mkldnn.is_available():
        isa = onednn_isa()
        assert isa not in ("unknown", "not available") and len(isa) > 3


def test_thread_count_is_read_each_time():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert cpu_info().torch_threads == 1
    finally:
        torch.set_num_threads(before)


def test_fingerprint_changes_with_what_changes_speed():
    info = cpu_info()
    assert info.fingerprint() == cpu_info().fingerprint()
    for changed in (
        replace(info, caps=(("ONEDNN_MAX_CPU_ISA", "AVX2"),)),
        replace(info, torch_threads=info.torch_threads + 1),
        replace(info, model=info.model + " v2"),
        replace(info, aten_capability="DEFAULT"),
    ):
        assert changed.fingerprint() != info.fingerprint()


def test_bench_extract_columns_stay_aligned_with_long_mode_names(monkeypatch):
    from dalf_model import bench

    monkeypatch.setattr(bench, "resolve_precision", lambda precision: "float32")
    rows = [bench.StageTimes("literal", 3.0, 0.6, 2.4, 1024, None), bench.StageTimes("float32-openvino", 0.7, 0.3, 0.4, 1024, None)]
    lines = bench.format_report(rows, 640, 480).splitlines()
    assert any("DALF extraction, 640x480;" in line for line in lines)  # the image size, not the column's width
    table = [line for line in lines if line.startswith(("mode", "literal", "float32-openvino"))]
    assert len(table) == 3 and len({line.index("x", 60) for line in table[1:]}) == 1
    assert len({len(line) for line in table}) == 1  # every row as wide as the header
