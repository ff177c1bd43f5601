"""Extraction speed benchmark: median seconds per image for each mode, side by side, on
one machine described in the header; optionally a per-stage profile with FLOP counts.

Run as ``dalf-retrieve bench-extract`` or ``python -m dalf_model.bench``. The images are
real photographs shipped with scikit-learn, resized to the requested size. Modes:
``literal`` (the specification followed literally, ``literal.py``: the baseline),
``float32``, ``bfloat16``, ``float32-openvino``, ``int8-hardnet`` and ``int8`` (the
extractor's precisions; the last three where OpenVINO is installed).
"""

from __future__ import annotations

import os
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from .cpu import cpu_info
from .extractor import DALFExtractor, load_dalf
from .precisions import OPENVINO_PRECISIONS, resolve_precision
from .image_io import to_gray_tensor
from .literal import literal_extract
from .network import DALF, detect
from .openvino_runtime import openvino_available
from .tuning import bfloat16_supported

SAMPLE_PHOTOS = ("china.jpg", "flower.jpg")
MODES = ("literal", "float32", "bfloat16", *OPENVINO_PRECISIONS)
PROFILED = ("float32", "bfloat16")  # OpenVINO's stages run out of reach of PyTorch's hooks


def default_modes() -> tuple[str, ...]:
    """Every mode this installation runs (OpenVINO's only where it is installed)."""
    return tuple(mode for mode in MODES if mode not in OPENVINO_PRECISIONS or openvino_available())


@dataclass(frozen=True)
class StageTimes:
    """Median seconds per image of one mode."""

    mode: str
    total: float
    backbone: float
    descriptors: float
    keypoints: float  # mean keypoints per image
    patch_batch: int | None  # polar patches per HardNet call (None: all at once)


@dataclass(frozen=True)
class StageProfile:
    """Median seconds and floating-point operations of one stage of an extraction."""

    stage: str
    seconds: float
    gflop: float


def sample_images(width: int = 640, height: int = 480) -> list[np.ndarray]:
    """The bundled scikit-learn photographs, resized to width x height RGB uint8."""
    from sklearn.datasets import load_sample_image

    return [cv2.resize(load_sample_image(name), (width, height), interpolation=cv2.INTER_AREA) for name in SAMPLE_PHOTOS]


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _median_seconds(run: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


@torch.inference_mode()
def time_literal(network: DALF, images: list[np.ndarray], repeats: int, top_k: int) -> StageTimes:
    """The literal baseline: whole extraction and backbone (descriptors = the rest)."""
    totals, backbones, counts = [], [], []
    for image in images:
        gray = to_gray_tensor(image)
        keypoints, _ = literal_extract(network, gray, top_k)  # warm-up
        totals.append(_median_seconds(lambda: literal_extract(network, gray, top_k), repeats))
        backbones.append(_median_seconds(lambda: network.dense(gray), repeats))
        counts.append(len(keypoints))
    total, backbone = statistics.median(totals), statistics.median(backbones)
    return StageTimes("literal", total, backbone, total - backbone, float(np.mean(counts)), None)


@torch.inference_mode()
def time_extractor(extractor: DALFExtractor, images: list[np.ndarray], repeats: int, top_k: int) -> StageTimes:
    """Median per-image seconds of the whole extraction and of its two halves."""
    totals, backbones, describes, counts = [], [], [], []
    for image in images:
        extractor.extract(image, top_k=top_k)  # warm-up: oneDNN picks its kernels
        totals.append(_median_seconds(lambda: extractor.extract(image, top_k=top_k), repeats))
        gray = to_gray_tensor(image)
        backbones.append(_median_seconds(lambda: extractor.dense(gray), repeats))
        dense = extractor.dense(gray)
        keypoints, _ = detect(dense.heatmap[0, 0], top_k, extractor.threshold)
        describes.append(_median_seconds(lambda: extractor.describe(gray, dense, keypoints), repeats))
        counts.append(len(keypoints))
    return StageTimes(
        extractor.precision,
        statistics.median(totals),
        statistics.median(backbones),
        statistics.median(describes),
        float(np.mean(counts)),
        extractor.patch_batch,
    )


def run(
    modes: tuple[str, ...] | None = None,
    width: int = 640,
    height: int = 480,
    repeats: int = 5,
    top_k: int = 1024,
    threads: int | None = None,
    weights: str | None = None,
) -> list[StageTimes]:
    """Time every mode (default: ``default_modes``) on the sample photographs with
    ``threads`` threads."""
    torch.set_num_threads(threads or os.cpu_count() or 1)
    modes = modes or default_modes()
    images = sample_images(width, height)
    results = []
    for mode in modes:
        extractor = load_dalf(weights, precision="float32" if mode == "literal" else mode)
        if mode == "literal":
            results.append(time_literal(extractor.network, images, repeats, top_k))
        else:
            results.append(time_extractor(extractor, images, repeats, top_k))
    return results


def format_report(results: list[StageTimes], width: int, height: int) -> str:
    """The machine, then a plain-text table with each mode's speed-up over the first."""
    emulated = "" if bfloat16_supported() else " (bfloat16 is emulated on this CPU)"
    column = max([len("mode"), *(len(r.mode) for r in results)])
    lines = [
        cpu_info().summary(),
        f"DALF extraction, {width}x{height}; auto precision here: {resolve_precision('auto')}{emulated}",
        f"{'mode':<{column}} {'s/image':>8} {'backbone':>9} {'describe':>9} {'keypoints':>9} {'batch':>6} {'speed-up':>8}",
    ]
    for r in results:
        batch = "all" if r.patch_batch is None else str(r.patch_batch)
        lines.append(
            f"{r.mode:<{column}} {r.total:>8.3f} {r.backbone:>9.3f} {r.descriptors:>9.3f} "
            f"{r.keypoints:>9.0f} {batch:>6} {results[0].total / r.total:>7.2f}x"
        )
    lines.append(f"peak RSS {peak_rss_mib():.0f} MiB")
    return "\n".join(lines)


def profile_stages(extractor: DALFExtractor, image: np.ndarray, repeats: int = 5, top_k: int = 1024) -> list[StageProfile]:
    """Median seconds and GFLOP of each stage of ``extractor.extract`` on one image.

    Stages are timed with forward hooks; what falls between them (interpolation, suppression,
    grid sampling, the TPS warp) is reported as one remainder. FLOPs count 2 per
    multiply-add of every convolution and linear layer.
    """
    network = extractor.inference_network
    stages = {
        "encoder block 1 (full)": network.net.encoder.blocks[0],
        "encoder block 2 (1/2)": network.net.encoder.blocks[1],
        "encoder block 3 (1/4)": network.net.encoder.blocks[2],
        "decoder step 1 (1/4)": network.net.decoder.convs[0],
        "decoder step 2 (1/2)": network.net.decoder.convs[1],
        "heat-map head (full)": network.net.decoder.conv_heatmap,
        "dense features (1/8)": network.net.features,
        "TPS parameter map (1/8)": network.tps_net.fcn,
        "TPS regression": network.tps_net.attn,
        "polar HardNet": network.hardnet,
        "fusion": network.fusion_layer,
    }
    seconds = {name: 0.0 for name in stages}
    flops = {name: 0.0 for name in stages}
    started: dict[str, float] = {}
    counting = [True]
    handles = []

    def count(name: str) -> Callable:
        def hook(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
            if counting[0] and isinstance(module, nn.Conv2d):
                per_output = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
                flops[name] += 2.0 * output.numel() * per_output
            elif counting[0] and isinstance(module, nn.Linear):
                flops[name] += 2.0 * output.numel() * module.in_features

        return hook

    def start(name: str) -> Callable:
        return lambda module, inputs: started.__setitem__(name, time.perf_counter())

    def stop(name: str) -> Callable:
        def hook(module: nn.Module, inputs: tuple, output: object) -> None:
            seconds[name] += time.perf_counter() - started[name]

        return hook

    for name, stage in stages.items():
        handles.append(stage.register_forward_pre_hook(start(name)))
        handles.append(stage.register_forward_hook(stop(name)))
        for layer in stage.modules():
            if isinstance(layer, (nn.Conv2d, nn.Linear)):
                handles.append(layer.register_forward_hook(count(name)))
    try:
        extractor.extract(image, top_k=top_k)  # warm-up, and the one pass that counts FLOPs
        counting[0] = False
        per_run: list[dict[str, float]] = []
        totals = []
        for _ in range(repeats):
            for name in seconds:
                seconds[name] = 0.0
            begin = time.perf_counter()
            extractor.extract(image, top_k=top_k)
            totals.append(time.perf_counter() - begin)
            per_run.append(dict(seconds))
    finally:
        for handle in handles:
            handle.remove()
    profile = [StageProfile(name, statistics.median(run[name] for run in per_run), flops[name] / 1e9) for name in stages]
    rest = statistics.median(totals) - sum(p.seconds for p in profile)
    return profile + [StageProfile("other (resize, NMS, sampling, TPS warp)", max(rest, 0.0), 0.0)]


def format_profile(profile: list[StageProfile], precision: str) -> str:
    """One line per stage: milliseconds, share, GFLOP and achieved GFLOP/s."""
    total_s = sum(p.seconds for p in profile)
    total_gflop = sum(p.gflop for p in profile)
    lines = [f"per-stage profile, {precision}", f"{'stage':<40} {'ms':>7} {'share':>6} {'GFLOP':>6} {'GFLOP/s':>8}"]
    for p in profile + [StageProfile("total", total_s, total_gflop)]:
        rate = f"{p.gflop / p.seconds:>8.1f}" if p.gflop and p.seconds else f"{'':>8}"
        lines.append(f"{p.stage:<40} {p.seconds * 1e3:>7.1f} {p.seconds / total_s:>6.1%} {p.gflop:>6.2f} {rate}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_report(run(), 640, 480))
