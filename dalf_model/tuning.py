"""Per-machine choice of how the polar HardNet runs, by measurement.

The HardNet over up to 1024 polar patches is half of an extraction, and what is fastest
for it differs between CPUs: bfloat16 is 2-3x faster than float32 with AMX or AVX-512 BF16
and several times slower without them; the patch batch that stays in cache and the memory
layout oneDNN prefers depend on the cache sizes and the kernel ISA. So the first extractor
built on a machine times every combination on synthetic patches (a few seconds, once) and
keeps the result in the user cache, keyed by ``cpu.CPUInfo.fingerprint`` (CPU, ISA caps,
threads, torch version). The backbone has one layout (channels-last), the fastest on every
ISA measured.

``precision="auto"`` then means bfloat16 only where it measured faster than float32, so auto
is never slower than float32.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from .cpu import cpu_info
from .descriptor import PolarHardNet
from .inference import fold_batchnorm
from .warper import PATCH_SIZE
from .weights import cache_dir

logger = logging.getLogger(__name__)

PATCH_BATCHES = (32, 64, 128)
PROBE_PATCHES = 256
PROBE_ROUNDS = 2  # timed rounds per candidate, after one warm-up round; the minimum counts
TUNING_FORMAT = 1


@dataclass(frozen=True)
class HardNetPlan:
    """How to run the polar HardNet in one precision, and how fast that was."""

    precision: str  # "float32" or "bfloat16"
    patch_batch: int
    channels_last: bool
    seconds_per_1024: float  # measured seconds for 1024 patches


@dataclass(frozen=True)
class Tuning:
    """The fastest plan per precision on one machine (bfloat16 only where native)."""

    fingerprint: str
    plans: dict[str, HardNetPlan]

    def fastest_precision(self) -> str:
        return min(self.plans.values(), key=lambda plan: plan.seconds_per_1024).precision

    def plan(self, precision: str) -> HardNetPlan:
        """The plan for ``precision``; bfloat16 without native kernels runs as float32 would."""
        chosen = self.plans.get(precision) or self.plans["float32"]
        return HardNetPlan(precision, chosen.patch_batch, chosen.channels_last, chosen.seconds_per_1024)


def bfloat16_supported() -> bool:
    """Whether oneDNN runs native bfloat16 kernels here (AVX-512 BF16 or AMX, not capped off)."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _probe_network(dtype: torch.dtype, channels_last: bool) -> torch.nn.Module:
    """A randomly initialised, folded HardNet: speed does not depend on the weights."""
    torch.manual_seed(0)
    network = fold_batchnorm(PolarHardNet())
    return network.to(dtype=dtype, memory_format=torch.channels_last if channels_last else torch.contiguous_format)


@torch.inference_mode()
def measure() -> Tuning:
    """Time every (precision, layout, patch batch) on synthetic patches; keep the fastest."""
    precisions = ("float32", "bfloat16") if bfloat16_supported() else ("float32",)
    generator = torch.Generator().manual_seed(0)
    patches = torch.rand(PROBE_PATCHES, 1, PATCH_SIZE, PATCH_SIZE, generator=generator)
    candidates = []
    for precision in precisions:
        for channels_last in (False, True):
            dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
            network, inputs = _probe_network(dtype, channels_last), patches.to(dtype)
            candidates += [(precision, channels_last, batch, network, inputs) for batch in PATCH_BATCHES]
    best: dict[tuple, float] = {}
    for round_ in range(PROBE_ROUNDS + 1):  # interleaved, so a noisy moment hits all alike
        for precision, channels_last, batch, network, inputs in candidates:
            start = time.perf_counter()
            for chunk in inputs.split(batch):
                network(chunk)
            seconds = time.perf_counter() - start
            key = (precision, channels_last, batch)
            if round_ > 0:
                best[key] = min(best.get(key, float("inf")), seconds)
    plans = {}
    for (precision, channels_last, batch), seconds in sorted(best.items(), key=lambda item: item[1]):
        if precision not in plans:
            plans[precision] = HardNetPlan(precision, batch, channels_last, seconds * 1024 / PROBE_PATCHES)
    return Tuning(cpu_info().fingerprint(), plans)


def _cache_path(fingerprint: str) -> Path:
    return cache_dir() / f"tuning-{fingerprint}.json"


def _load(path: Path, fingerprint: str) -> Tuning | None:
    try:
        data = json.loads(path.read_text())
        if data.get("format") != TUNING_FORMAT or data.get("fingerprint") != fingerprint:
            return None
        return Tuning(fingerprint, {name: HardNetPlan(**plan) for name, plan in data["plans"].items()})
    except (OSError, ValueError, KeyError, TypeError):
        return None  # absent or unreadable: measure again


def _save(path: Path, tuning: Tuning) -> None:
    data = {"format": TUNING_FORMAT, "fingerprint": tuning.fingerprint, "cpu": asdict(cpu_info()),
            "plans": {name: asdict(plan) for name, plan in tuning.plans.items()}}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".tmp", delete=False) as handle:
            json.dump(data, handle, indent=1)
        os.replace(handle.name, path)
    except OSError as err:
        logger.warning("could not keep the CPU tuning in %s (%s); it will be measured again next time", path, err)


_memo: dict[str, Tuning] = {}


def machine_tuning() -> Tuning:
    """This machine's tuning: from memory, else the user cache, else measured now."""
    fingerprint = cpu_info().fingerprint()
    if fingerprint in _memo:
        return _memo[fingerprint]
    path = _cache_path(fingerprint)
    tuning = _load(path, fingerprint)
    if tuning is None:
        logger.info("timing the polar HardNet settings on this CPU (once per machine, a few seconds)")
        tuning = measure()
        _save(path, tuning)
    _memo[fingerprint] = tuning
    return tuning


def keep_in_cache() -> Path:
    """Write this machine's tuning (remembered, read or measured) into the current user
    cache and return its path, so that processes started with that cache read it instead of
    measuring it again."""
    tuning = machine_tuning()
    path = _cache_path(tuning.fingerprint)
    if not path.is_file():
        _save(path, tuning)
    return path
