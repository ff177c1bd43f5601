"""``DALFExtractor``: images in, keypoints and descriptors out.

Wraps the network with everything a user needs around it: image and mask handling,
optional downscaling of large images, masking before top-k, empty results instead of
failures, a bfloat16 fast mode, and an OpenCV-style ``detectAndCompute``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from .errors import DALFError
from .features import Features
from .precisions import OPENVINO_PRECISIONS, resolve_precision
from .image_io import ImageSource, load_image, load_mask, to_gray_tensor
from .inference import fold_batchnorm
from .network import DALF, DETECTION_THRESHOLD, DenseOutput, SparseOutput, detect
from .openvino_runtime import compile_networks
from .tuning import bfloat16_supported, machine_tuning
from .warper import MAX_RADIUS
from .weights import WEIGHTS_SHA256, file_sha256, load_state, resolve_weights

logger = logging.getLogger(__name__)

MaskSource = ImageSource


class DALFExtractor:
    """DALF keypoints and descriptors, inside an optional object mask.

    Args:
        network: a ``DALF`` with weights loaded.
        precision: "auto" is the fastest on this CPU (``resolve_precision``); "float32"
            matches the reference up to float32 rounding (as close as the reference is to
            itself on another CPU); "bfloat16" also runs the polar HardNet in bfloat16: the
            same keypoints, descriptors close but not equal; "int8" runs the middle layers
            of both networks quantised on OpenVINO (``openvino_runtime``), the heat map's
            path in float32: about 2x faster, nearly float32's keypoints; "int8-hardnet"
            runs the backbone in float32 on OpenVINO (float32's keypoints, up to rounding)
            and the HardNet's middle layers in int8, retrieving within the benchmark's
            noise of float32 (docs/speed.md), so auto may pick it (int8 lost 0.9 AUC: by
            name only); "float32-openvino" runs
            both networks in float32 on OpenVINO: float32's features up to rounding, faster
            on some CPUs.
        threshold: minimum heat-map logit of a keypoint.
        device: torch device to run on.
        weights_sha256: the checkpoint's checksum, recorded by indexes built with it.
        patch_batch: polar patches per HardNet call; None: what measured fastest on this
            CPU (``tuning.machine_tuning``), as is the HardNet's memory layout.

    Attributes:
        network: the network as loaded (BatchNorm unfolded, float32).
        inference_network: the copy ``extract`` runs (BatchNorm folded, channels-last).
        compiled: on OpenVINO, the backbone and HardNet ``extract`` runs instead of the copy's.
    """

    def __init__(
        self,
        network: DALF,
        *,
        precision: str = "float32",
        threshold: float = DETECTION_THRESHOLD,
        device: str | torch.device = "cpu",
        weights_sha256: str | None = None,
        patch_batch: int | None = None,
    ) -> None:
        precision = resolve_precision(precision)
        self.device = torch.device(device)
        self.precision = precision
        self.threshold = threshold
        self.weights_sha256 = weights_sha256
        self.network = network.eval().to(self.device)
        # tuned on CPUs; OpenVINO takes all patches in one call, its fastest
        on_openvino = precision in OPENVINO_PRECISIONS
        plan = machine_tuning().plan(precision) if self.device.type == "cpu" and not on_openvino else None
        self.patch_batch = patch_batch or (plan.patch_batch if plan else None)
        self.inference_network = fold_batchnorm(self.network)
        self.compiled = compile_networks(self.inference_network, precision) if on_openvino else None
        # Channels-last backbone: oneDNN's fastest float32 layout on every x86 ISA measured.
        # Folding and the layout move the heat map by float rounding only, as another CPU or
        # thread count does; bfloat16 stays out of the backbone, where it would shift logits
        # by several units and change which keypoints are detected.
        self.inference_network.net.to(memory_format=torch.channels_last)
        self.inference_network.tps_net.fcn.to(memory_format=torch.channels_last)
        if precision == "bfloat16" and self.device.type == "cpu" and not bfloat16_supported():
            logger.warning("this CPU has no native bfloat16 kernels; the fast mode may be slow")
        self.inference_network.hardnet.to(
            dtype=torch.bfloat16 if precision == "bfloat16" else torch.float32,
            memory_format=torch.channels_last if plan and plan.channels_last else torch.contiguous_format,
        )

    @torch.inference_mode()
    def extract(
        self, image: ImageSource, mask: MaskSource | None = None, top_k: int = 1024
    ) -> Features:
        """Detect and describe up to ``top_k`` keypoints.

        Args:
            image: a path, or an H x W (gray), H x W x 3 (RGB) or H x W x 4 (RGBA) array,
                uint8, uint16 or float in [0, 1].
            mask: a path or H x W array, non-zero = object; keypoints outside are dropped
                before ``top_k`` is applied.
            top_k: the most keypoints to return.

        Returns:
            ``Features`` sorted by descending score; empty arrays when nothing is detected.
        """
        if top_k < 0:
            raise DALFError(f"top_k must be >= 0, got {top_k}")
        pixels = load_image(image)
        gray = to_gray_tensor(pixels)
        size = tuple(gray.shape[-2:])
        keep = None if mask is None else load_mask(mask, size)
        gray = gray.to(self.device)
        dense = self.dense(gray)
        keep_tensor = None if keep is None else torch.from_numpy(keep).to(self.device)
        keypoints, scores = detect(dense.heatmap[0, 0], top_k, self.threshold, keep_tensor)
        if len(keypoints) == 0:
            return Features.empty(size)
        sparse = self.describe(gray, dense, keypoints)
        return Features(
            keypoints.cpu().numpy(),
            scores.float().cpu().numpy(),
            sparse.descriptors.cpu().numpy().astype(np.float32),
            size,
        )

    def dense(self, gray: torch.Tensor) -> DenseOutput:
        """The backbone's outputs for a 1 x 1 x H x W gray image, as this precision runs it."""
        return self.compiled.dense(gray) if self.compiled else self.inference_network.dense(gray)

    def describe(self, gray: torch.Tensor, dense: DenseOutput, keypoints: torch.Tensor) -> SparseOutput:
        """The descriptors of N x 2 pixel keypoints of ``gray``, as this precision runs it."""
        hardnet = self.compiled.hardnet if self.compiled else None
        return self.inference_network.describe(gray, dense, keypoints, patch_batch=self.patch_batch, hardnet=hardnet)

    def extract_batch(
        self,
        images: Sequence[ImageSource],
        masks: Sequence[MaskSource | None] | None = None,
        top_k: int = 1024,
    ) -> list[Features]:
        """``extract`` over a list of images (and optional masks, one per image or None)."""
        if masks is not None and len(masks) != len(images):
            raise DALFError(f"got {len(masks)} masks for {len(images)} images")
        masks = masks if masks is not None else [None] * len(images)
        return [self.extract(image, mask, top_k) for image, mask in zip(images, masks)]

    def detectAndCompute(  # noqa: N802 - OpenCV's name, so it drops into OpenCV code
        self, image: ImageSource, mask: MaskSource | None = None, top_k: int = 1024
    ) -> tuple[list[cv2.KeyPoint], np.ndarray]:
        """OpenCV-style: a list of ``cv2.KeyPoint`` and an N x 128 float32 descriptor array."""
        features = self.extract(image, mask, top_k)
        size = 2.0 * MAX_RADIUS  # patch diameter
        keypoints = [
            cv2.KeyPoint(float(x), float(y), size, -1.0, float(score))
            for (x, y), score in zip(features.keypoints, features.scores)
        ]
        return keypoints, features.descriptors


def load_dalf(
    weights: str | os.PathLike | None = None,
    device: str | torch.device = "cpu",
    *,
    precision: str = "float32",
    sha256: str | None = WEIGHTS_SHA256,
) -> DALFExtractor:
    """Build the network, load the released weights and wrap them in an extractor.

    Weights resolve as ``weights`` > $DALF_WEIGHTS > user cache > checked download; a
    checkpoint written by training loads as it is, and ``sha256=None`` skips the check of
    any other file.
    """
    path = resolve_weights(weights, sha256=sha256)
    network = DALF()
    load_state(network, path)
    checksum = file_sha256(path)  # the released one's or a trained one's: what indexes record
    return DALFExtractor(
        network, precision=precision, device=device, weights_sha256=checksum
    )
