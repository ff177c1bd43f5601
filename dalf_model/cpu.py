"""What this CPU is and which kernels torch runs on it, so that speed figures from two
machines can be compared and per-machine tuning can be keyed on it.

The instruction sets that matter for DALF's convolutions are AVX2 (every x86-64 CPU this
runs on in practice), AVX-512, AVX-512 BF16 and AMX (native bfloat16). Torch can be capped
below what the CPU has: ``ONEDNN_MAX_CPU_ISA`` caps oneDNN (convolutions) and
``ATEN_CPU_CAPABILITY`` caps ATen's own vectorised kernels (interpolation, grid sampling,
reductions). Both caps are part of the description and of the tuning key.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import torch

ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx_vnni", "avx512_vnni", "amx_bf16", "amx_tile")
CAP_VARIABLES = ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY")
CPUINFO = Path("/proc/cpuinfo")
CPU_TOPOLOGY = Path("/sys/devices/system/cpu")


@dataclass(frozen=True)
class CPUInfo:
    """The CPU and the kernels torch picks on it."""

    model: str
    flags: tuple[str, ...]  # those of ``ISA_FLAGS`` the CPU reports
    logical_cores: int
    physical_cores: int  # fewer than logical_cores where SMT siblings share execution units
    torch_threads: int
    aten_capability: str  # ATen's vectorised kernels: DEFAULT, AVX2, AVX512
    caps: tuple[tuple[str, str], ...]  # the capping environment variables that are set
    torch_version: str

    def summary(self) -> str:
        """Two lines: the CPU, then torch's view of it (with oneDNN's own ISA banner)."""
        flags = " ".join(flag.upper() for flag in self.flags) or "none known"
        caps = ", ".join(f"{name}={value}" for name, value in self.caps)
        return (
            f"CPU: {self.model}, {self.logical_cores} logical cores on {self.physical_cores} physical; ISA: {flags}\n"
            f"torch {self.torch_version}, {self.torch_threads} threads; ATen kernels: {self.aten_capability}; "
            f"oneDNN: {onednn_isa()}" + (f"; capped by {caps}" if caps else "")
        )

    def fingerprint(self) -> str:
        """A short key that changes whenever a tuning result may no longer hold."""
        fields = (
            self.model, self.flags, self.logical_cores, self.physical_cores,
            self.torch_threads, self.aten_capability, self.caps, self.torch_version,
        )
        return hashlib.sha256(repr(fields).encode()).hexdigest()[:16]


def _cpuinfo_fields() -> dict[str, str]:
    """The first processor's ``key: value`` lines of /proc/cpuinfo (empty off Linux)."""
    fields: dict[str, str] = {}
    try:
        text = CPUINFO.read_text()
    except OSError:
        return fields
    for line in text.split("\n\n", 1)[0].splitlines():
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    return fields


def _physical_cores(logical: int) -> int:
    """Distinct (package, core) pairs in the Linux CPU topology; ``logical`` where unknown."""
    cores = set()
    for topology in CPU_TOPOLOGY.glob("cpu[0-9]*/topology"):
        try:
            cores.add(((topology / "physical_package_id").read_text(), (topology / "core_id").read_text()))
        except OSError:
            continue
    return len(cores) or logical


@functools.cache
def onednn_isa() -> str:
    """oneDNN's own name for the ISA it dispatches to, read from its verbose banner.

    oneDNN prints the banner to the C-level stdout the first time verbose output is on, so
    file descriptor 1 is pointed at a temporary file for one small convolution.
    """
    if not torch.backends.mkldnn.is_available():
        return "not available"
    libc = ctypes.CDLL(None)
    with tempfile.TemporaryFile() as capture:
        try:
            saved = os.dup(1)
        except OSError:  # no standard output to borrow
            return "unknown"
        libc.fflush(None)
        os.dup2(capture.fileno(), 1)
        try:
            with torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):
                torch.nn.functional.conv2d(torch.ones(1, 8, 64, 64), torch.ones(8, 8, 3, 3))
            libc.fflush(None)
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        capture.seek(0)
        banner = capture.read().decode(errors="replace")
    for line in banner.splitlines():
        if ",isa:" in line:
            return line.split(",isa:", 1)[1].strip()
    return "unknown"


@functools.cache
def _static_info() -> CPUInfo:
    fields = _cpuinfo_fields()
    reported = set(fields.get("flags", "").split())
    logical = os.cpu_count() or 1
    return CPUInfo(
        model=fields.get("model name") or platform.processor() or platform.machine(),
        flags=tuple(flag for flag in ISA_FLAGS if flag in reported),
        logical_cores=logical,
        physical_cores=_physical_cores(logical),
        torch_threads=torch.get_num_threads(),
        aten_capability=torch.backends.cpu.get_cpu_capability(),
        caps=tuple((name, os.environ[name]) for name in CAP_VARIABLES if name in os.environ),
        torch_version=torch.__version__,
    )


def cpu_info() -> CPUInfo:
    """Describe this machine. Read once per process, except the torch thread count, which
    is the one in force now."""
    return replace(_static_info(), torch_threads=torch.get_num_threads())
