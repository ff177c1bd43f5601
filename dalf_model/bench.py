"""Extraction speed benchmark: median seconds per image for each precision, side by side.

Run as ``dalf-retrieve bench-extract`` or ``python -m dalf_model.bench``. The images are
real photographs shipped with scikit-learn, resized to the requested size.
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

from .extractor import load_dalf
from .image_io import to_gray_tensor
from .network import detect

SAMPLE_PHOTOS = ("china.jpg", "flower.jpg")


@dataclass(frozen=True)
class StageTimes:
    """Median seconds per image of one precision."""

    precision: str
    total: float
    backbone: float
    descriptors: float
    keypoints: float  # mean keypoints per image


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
def time_precision(
    precision: str, images: list[np.ndarray], repeats: int, top_k: int, weights: str | None = None
) -> StageTimes:
    """Median per-image seconds of the whole extraction and of its two halves."""
    extractor = load_dalf(weights, precision=precision)
    network = extractor.inference_network
    totals, backbones, describes, counts = [], [], [], []
    for image in images:
        extractor.extract(image, top_k=top_k)  # warm-up: oneDNN picks its kernels
        totals.append(_median_seconds(lambda: extractor.extract(image, top_k=top_k), repeats))
        gray = to_gray_tensor(image)
        backbones.append(_median_seconds(lambda: network.dense(gray), repeats))
        dense = network.dense(gray)
        keypoints, _ = detect(dense.heatmap[0, 0], top_k, extractor.threshold)
        describes.append(_median_seconds(lambda: network.describe(gray, dense, keypoints, extractor.patch_batch), repeats))
        counts.append(len(keypoints))
    return StageTimes(
        precision,
        statistics.median(totals),
        statistics.median(backbones),
        statistics.median(describes),
        float(np.mean(counts)),
    )


def run(
    precisions: tuple[str, ...] = ("float32", "bfloat16"),
    width: int = 640,
    height: int = 480,
    repeats: int = 5,
    top_k: int = 1024,
    threads: int | None = None,
    weights: str | None = None,
) -> list[StageTimes]:
    """Time every precision on the sample photographs with ``threads`` torch threads."""
    torch.set_num_threads(threads or os.cpu_count() or 1)
    images = sample_images(width, height)
    return [time_precision(p, images, repeats, top_k, weights) for p in precisions]


def format_report(results: list[StageTimes], width: int, height: int) -> str:
    """A plain-text table with the ratio to the first precision."""
    lines = [
        f"DALF extraction, {width}x{height}, {torch.get_num_threads()} threads, torch {torch.__version__}",
        f"{'precision':<10} {'s/image':>8} {'backbone':>9} {'describe':>9} {'keypoints':>9} {'speed-up':>8}",
    ]
    for r in results:
        lines.append(
            f"{r.precision:<10} {r.total:>8.3f} {r.backbone:>9.3f} {r.descriptors:>9.3f} "
            f"{r.keypoints:>9.0f} {results[0].total / r.total:>7.2f}x"
        )
    lines.append(f"peak RSS {peak_rss_mib():.0f} MiB")
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_report(run(), 640, 480))
