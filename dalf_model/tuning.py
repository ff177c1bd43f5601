"""Per-machine choice of how the polar HardNet runs, and of what ``auto`` means, by measurement.

The HardNet over up to 1024 polar patches is half of an extraction, and what is fastest
for it differs between CPUs: bfloat16 is 2-3x faster than float32 with AMX or AVX-512 BF16
and several times slower without them; the patch batch that stays in cache and the memory
layout oneDNN prefers depend on the cache sizes and the kernel ISA. So the first extractor
built on a machine times every combination on synthetic patches, once (about 30 s on a
2-core AMD EPYC with OpenVINO installed: 8 s for PyTorch's candidates, the rest converting
and timing OpenVINO's precisions), and keeps the result in the user cache, keyed by
``cpu.CPUInfo.fingerprint`` (CPU, ISA caps, threads, torch version). The backbone has one layout (channels-last), the fastest on every
ISA measured; it is timed too, since "float32-openvino" replaces it with OpenVINO's.

``precision="auto"`` then means the fastest of ``AUTO_PRECISIONS`` on this machine's two
networks (backbone at 640x480 plus HardNet over 1,024 patches), so auto is never slower than
float32. Those are the precisions whose retrieval the benchmark measured within 0.5 AUC of
float32 (docs/speed.md), on average over eight hard-preset cells: "int8-hardnet" (float32's
keypoints, the HardNet's middle layers int8; -0.35). "int8" (the backbone's middle layers
int8 too, 98% of the keypoints within 1.5 pixels) is faster still but lost 0.88 on the same
cells, and 3 of 42 first hits confidently wrong on one of them, so it is chosen by name only.
The OpenVINO ones are timed only where OpenVINO is installed.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import torch

from .cpu import cpu_info
from .descriptor import PolarHardNet
from .inference import fold_batchnorm
from .network import DALF
from .openvino_runtime import openvino_available, probe_seconds_apart, runtime_versions
from .timing import fastest_seconds
from .warper import PATCH_SIZE
from .weights import cache_dir

logger = logging.getLogger(__name__)

PATCH_BATCHES = (32, 64, 128)
PROBE_PATCHES = 256
PROBE_ROUNDS = 2  # timed rounds per candidate, after one warm-up round; the minimum counts
TUNING_FORMAT = 4
AUTO_PRECISIONS = ("float32", "bfloat16", "float32-openvino", "int8-hardnet")  # "int8" measured less accurate (above)
PROBE_IMAGE = (480, 640)  # height, width the backbone is timed at


@dataclass(frozen=True)
class HardNetPlan:
    """How to run the polar HardNet in one precision, and how fast that was."""

    precision: str  # "float32" or "bfloat16"
    patch_batch: int
    channels_last: bool
    seconds_per_1024: float  # measured seconds for 1024 patches


@dataclass(frozen=True)
class Tuning:
    """The fastest HardNet plan per PyTorch precision on one machine (bfloat16 only where
    native), and how long each precision ``auto`` may pick takes in its two networks."""

    fingerprint: str
    plans: dict[str, HardNetPlan]
    backbone_seconds: float = 0.0  # PyTorch's float32 backbone at 640x480
    openvino_seconds: dict[str, float] = field(default_factory=dict)  # both networks, per OpenVINO precision timed

    def network_seconds(self) -> dict[str, float]:
        """Seconds of the backbone plus 1,024 patches through the HardNet, per precision timed."""
        seconds = {name: self.backbone_seconds + plan.seconds_per_1024 for name, plan in self.plans.items()}
        return {**seconds, **self.openvino_seconds}

    def fastest_precision(self) -> str:
        """The fastest of ``AUTO_PRECISIONS`` timed here."""
        seconds = {name: value for name, value in self.network_seconds().items() if name in AUTO_PRECISIONS}
        return min(seconds, key=seconds.__getitem__)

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
    best = fastest_seconds({(precision, channels_last, batch): partial(_run_batched, network, inputs, batch)
                            for precision, channels_last, batch, network, inputs in candidates}, PROBE_ROUNDS)
    plans = {}
    for (precision, channels_last, batch), seconds in sorted(best.items(), key=lambda item: item[1]):
        if precision not in plans:
            plans[precision] = HardNetPlan(precision, batch, channels_last, seconds * 1024 / PROBE_PATCHES)
    threads = torch.get_num_threads()
    openvino = probe_seconds_apart(threads, PROBE_ROUNDS) if openvino_available() else {}
    return Tuning(cpu_info().fingerprint(), plans, _backbone_seconds(), openvino)


def _backbone_seconds() -> float:
    """The float32 backbone (channels-last, as the extractor runs it) on a 640x480 image."""
    torch.manual_seed(0)
    network = fold_batchnorm(DALF())
    network.net.to(memory_format=torch.channels_last)
    network.tps_net.fcn.to(memory_format=torch.channels_last)
    gray = torch.rand(1, 1, *PROBE_IMAGE)
    return fastest_seconds({"backbone": partial(network.dense, gray)}, PROBE_ROUNDS)["backbone"]


def _run_batched(network: torch.nn.Module, patches: torch.Tensor, batch: int) -> None:
    for chunk in patches.split(batch):
        network(chunk)


def _cache_path(fingerprint: str) -> Path:
    return cache_dir() / f"tuning-{fingerprint}.json"


def _load(path: Path, fingerprint: str) -> Tuning | None:
    try:
        data = json.loads(path.read_text())
        if (data.get("format"), data.get("fingerprint"), data.get("runtimes")) != (TUNING_FORMAT, fingerprint, runtime_versions()):
            return None  # another format, machine, or OpenVINO installed since
        plans = {name: HardNetPlan(**plan) for name, plan in data["plans"].items()}
        return Tuning(fingerprint, plans, float(data["backbone_seconds"]), dict(data["openvino_seconds"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None  # absent or unreadable: measure again


def _save(path: Path, tuning: Tuning) -> None:
    data = {"format": TUNING_FORMAT, "fingerprint": tuning.fingerprint, "runtimes": runtime_versions(), "cpu": asdict(cpu_info()),
            "plans": {name: asdict(plan) for name, plan in tuning.plans.items()},
            "backbone_seconds": tuning.backbone_seconds, "openvino_seconds": tuning.openvino_seconds}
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
        logger.info("timing DALF's networks on this CPU (once per machine, about half a minute)")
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
