"""The backbone and the polar HardNet compiled by OpenVINO, in float32 or int8.

Why: the two networks are nearly all of an extraction's arithmetic (the README's profile),
and OpenVINO's CPU plugin runs them faster than PyTorch: on a 2-core AMD EPYC (AVX2, one
thread) float32 took the backbone from 0.62 to 0.41 s at 640x480 and the HardNet from 1.46
to 0.81 s for 1,024 patches, and int8 to 0.24 and 0.48 s. Precisions (``NETWORKS_OF``):
"float32-openvino" converts both as they are (float32's features up to rounding: one
``auto`` may pick, where ``tuning`` timed it faster), "int8-hardnet" quantises the HardNet
but its first and last layers, "int8" both networks. int8 comes from post-training
quantisation (NNCF, with its full bias correction: the fast one left the HardNet's output at
a median cosine of 0.95 to float32's, the full one 0.994), calibrated on the photographs
bundled with scikit-image and scikit-learn (the demo's textures) and the polar patches the
float32 network cuts from them. "int8-hardnet" keeps float32's keypoints and retrieves within
the benchmark's noise of float32, so ``auto`` may pick it too; "int8" moves the keypoints and
is 2-4 AUC worse on whole photos of small objects in clutter, so it is only asked for
(docs/speed.md).

The models are kept in the user cache as OpenVINO IR, keyed by the network's parameters,
the library versions and the precision: quantising takes about a minute, once.
Everything between the networks (detection, sampling, the TPS warp, the fusion layer)
stays in PyTorch.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import DALFError
from .network import DALF, DETECTION_THRESHOLD, DenseOutput, detect
from .warper import PATCH_SIZE
from .weights import cache_dir

logger = logging.getLogger(__name__)

CALIBRATION_SIZE = (640, 480)  # width, height of the calibration photographs
CALIBRATION_PATCH_BATCH = 256  # polar patches per calibration sample of the HardNet
CALIBRATION_KEYPOINTS = 1024
RUNTIME_FORMAT = 4  # of the cached models: a change re-quantises
SKIMAGE_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "grass", "gravel")
SKLEARN_PHOTOS = ("china.jpg", "flower.jpg")
INSTALL_HINT = "pip install 'dalf-retrieval[openvino]'"
TELEMETRY_OPT_OUT = "OPENVINO_TELEMETRY_OPTOUT"  # OpenVINO's conversion and NNCF report usage by default


def _without_telemetry() -> None:
    """Keep OpenVINO's and NNCF's usage reports off in this process unless the user asked
    for them (the variable set to anything): a library converting models on the user's
    behalf should not report on it, and its sending threads hang without a network."""
    os.environ.setdefault(TELEMETRY_OPT_OUT, "1")


def openvino_available() -> bool:
    """Whether OpenVINO and NNCF (the int8 path's two libraries) are installed; found
    without importing them (NNCF's import takes seconds)."""
    return all(importlib.util.find_spec(package) is not None for package in ("openvino", "nncf"))


def model_version() -> str:
    """What the compiled models of a precision depend on besides the weights: the library
    versions and ``RUNTIME_FORMAT`` (a cache of features made with them names it)."""
    return f"{runtime_versions()}-{RUNTIME_FORMAT}"


def runtime_versions() -> str:
    """The installed OpenVINO's and NNCF's versions ("" without them)."""
    return "-".join(metadata.version(package) for package in ("openvino", "nncf")) if openvino_available() else ""


class _Dense(nn.Module):
    """The backbone as one graph: gray image -> (heat map, features, TPS features)."""

    def __init__(self, network: DALF) -> None:
        super().__init__()
        self.net, self.fcn = network.net, network.tps_net.fcn

    def forward(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        heatmap, features = self.net(gray)
        return heatmap, features, self.fcn(features)


class CompiledNetworks:
    """The backbone and the HardNet of one network, compiled for this CPU. An OpenVINO
    inference request serves one call at a time, so each thread gets its own (the service
    extracts on several)."""

    def __init__(self, dense, hardnet) -> None:
        self._models = {"dense": dense, "hardnet": hardnet}
        self._local = threading.local()

    def _run(self, which: str, inputs: np.ndarray) -> list[np.ndarray]:
        requests = self._local.__dict__.setdefault("requests", {})
        if which not in requests:
            requests[which] = self._models[which].create_infer_request()
        return list(requests[which].infer(inputs).values())

    def dense(self, gray: torch.Tensor) -> DenseOutput:
        """``DALF.dense`` of a 1 x 1 x H x W float32 gray image."""
        heatmap, features, tps_features = self._run("dense", gray.float().numpy())
        return DenseOutput(torch.from_numpy(heatmap), torch.from_numpy(features), torch.from_numpy(tps_features))

    def hardnet(self, patches: torch.Tensor) -> torch.Tensor:
        """``PolarHardNet`` of N x 1 x 32 x 32 float32 patches: N x 64."""
        (invariant,) = self._run("hardnet", np.ascontiguousarray(patches.float().numpy()))
        return torch.from_numpy(invariant).flatten(1)


def _quantised(model, dataset, **options):
    """``nncf.quantize`` with its progress bars on standard error: on standard output they
    would end up in a command's answer (``query --json`` on the first int8 extraction)."""
    import nncf

    nncf.set_log_level(logging.WARNING)  # its notes on each quantiser placed; its progress bars stay
    with contextlib.redirect_stdout(sys.stderr):
        return nncf.quantize(model, dataset, **options)


def parameters_digest(network: nn.Module) -> str:
    """sha256 of a network's parameters and buffers, in order: what its compiled models are
    keyed by (a checkpoint's file checksum would miss a network changed in memory)."""
    digest = hashlib.sha256()
    for name, tensor in network.state_dict().items():
        digest.update(name.encode() + tensor.detach().float().contiguous().numpy().tobytes())
    return digest.hexdigest()


def calibration_photos() -> list[np.ndarray]:
    """The bundled photographs int8 is calibrated on, gray float32 1 x 1 x H x W in [0, 1]."""
    import cv2
    import skimage.data
    from sklearn.datasets import load_sample_image

    from .image_io import to_gray_tensor

    photos = [getattr(skimage.data, name)() for name in SKIMAGE_PHOTOS] + [load_sample_image(name) for name in SKLEARN_PHOTOS]
    return [to_gray_tensor(cv2.resize(photo, CALIBRATION_SIZE, interpolation=cv2.INTER_AREA)).numpy() for photo in photos]


@torch.inference_mode()
def _calibration_patches(network: DALF, photos: list[np.ndarray]) -> list[np.ndarray]:
    """The polar patches the float32 network cuts around its keypoints of ``photos``, in
    batches of ``CALIBRATION_PATCH_BATCH``."""
    batches = []
    for photo in photos:
        gray = torch.from_numpy(photo)
        dense = network.dense(gray)
        keypoints, _ = detect(dense.heatmap[0, 0], CALIBRATION_KEYPOINTS, DETECTION_THRESHOLD)
        if len(keypoints):
            patches = network.describe(gray, dense, keypoints, patch_batch=CALIBRATION_PATCH_BATCH).patches
            batches += [chunk.numpy() for chunk in patches.split(CALIBRATION_PATCH_BATCH)]
    return batches


NETWORKS_OF = {  # precision -> (backbone, HardNet)
    "float32-openvino": ("float32", "float32"),
    "int8-hardnet": ("float32", "int8"),
    "int8": ("int8", "int8"),
}


def _float_models(network: DALF, gray: torch.Tensor, patches: torch.Tensor) -> tuple:
    """The backbone and the HardNet converted to OpenVINO as they are (float32), traced on
    the example inputs, with dynamic image and batch sizes."""
    import openvino as ov

    with warnings.catch_warnings():  # the conversion traces the networks; its notes on tracing are not the user's business
        warnings.simplefilter("ignore")
        dense = ov.convert_model(_Dense(network).eval(), example_input=gray, input=[(1, 1, -1, -1)])
        hardnet = ov.convert_model(network.hardnet.float().eval(), example_input=patches, input=[(-1, 1, PATCH_SIZE, PATCH_SIZE)])
    return dense, hardnet


def _made_models(network: DALF, precision: str) -> tuple:
    """``precision``'s backbone and HardNet as OpenVINO models, quantised where it asks (only
    then are the calibration photos run through the float32 network)."""
    width, height = CALIBRATION_SIZE
    dense, hardnet = _float_models(network, torch.zeros(1, 1, height, width), torch.zeros(8, 1, PATCH_SIZE, PATCH_SIZE))
    dense_precision, hardnet_precision = NETWORKS_OF[precision]
    if hardnet_precision == "int8":
        import nncf

        logger.warning("quantising DALF to %s for this machine's OpenVINO (once, about a minute)", precision)
        photos = calibration_photos()
        patches = _calibration_patches(network, photos)
        if dense_precision == "int8":
            dense = _quantised(dense, nncf.Dataset(photos), subset_size=len(photos), fast_bias_correction=False)
        hardnet = _quantised(hardnet, nncf.Dataset(patches), subset_size=len(patches), fast_bias_correction=False,
                             ignored_scope=_float_hardnet_layers(hardnet))
    return dense, hardnet


def _float_hardnet_layers(hardnet):
    """The HardNet's convolutions int8 leaves in float32: the first (one input channel) and
    the four radial ones after the angle pooling (the descriptor's own layers), together
    under 2% of its arithmetic. Quantised, they moved the most matches for the least time:
    on the hard preset's photos the mutual nearest neighbours float32 finds kept 82.5% with
    every layer int8, 87.5% with these in float32 (docs/speed.md)."""
    import nncf

    convolutions = [op.get_friendly_name() for op in hardnet.get_ordered_ops() if op.get_type_name() == "Convolution"]
    return nncf.IgnoredScope(names=convolutions[:1] + convolutions[-4:])


def _cached_models(network: DALF, precision: str, directory: Path) -> tuple:
    """``precision``'s two OpenVINO models: read from ``directory``, else made now and
    written there (atomically: a directory renamed into place)."""
    _without_telemetry()
    import openvino as ov

    names = ("dense.xml", "hardnet.xml")
    if all((directory / name).is_file() for name in names):
        try:
            return tuple(ov.Core().read_model(directory / name) for name in names)
        except RuntimeError as err:
            logger.warning("the cached OpenVINO models in %s cannot be read (%s); converting again", directory, err)
    models = _made_models(network, precision)
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=directory.parent, prefix=".staging-"))
        for name, model in zip(names, models):
            ov.save_model(model, staging / name, compress_to_fp16=False)
        os.replace(staging, directory)
    except OSError as err:
        logger.warning("could not keep the OpenVINO models in %s (%s); they will be converted again next time", directory, err)
    return models


def _compile(dense, hardnet, threads: int) -> CompiledNetworks:
    import openvino as ov

    settings = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
    core = ov.Core()
    return CompiledNetworks(core.compile_model(dense, "CPU", settings), core.compile_model(hardnet, "CPU", settings))


def compile_networks(network: DALF, precision: str, threads: int | None = None) -> CompiledNetworks:
    """``network``'s backbone and HardNet (BatchNorm folded, float32) on OpenVINO for
    ``threads`` CPU threads (default: PyTorch's), in ``NETWORKS_OF[precision]``: int8
    quantises both, int8-hardnet the HardNet only (the backbone in float32 finds float32's
    keypoints), float32-openvino neither."""
    if not openvino_available():
        raise DALFError(f"{precision} runs on OpenVINO and NNCF, which are not installed ({INSTALL_HINT})")
    _without_telemetry()
    key = f"{parameters_digest(network)[:16]}-{model_version()}"
    dense, hardnet = _cached_models(network, precision, cache_dir() / "openvino" / key / precision)
    return _compile(dense, hardnet, threads or torch.get_num_threads())


def probe_seconds(threads: int, rounds: int = 2) -> dict[str, float]:
    """Seconds the OpenVINO precisions ``auto`` may pick ("float32-openvino",
    "int8-hardnet") spend in their two networks on this CPU: the backbone on a 640x480 image
    and the HardNet over 1,024 patches (the minimum of ``rounds`` after a warm-up). Random
    weights: speed does not depend on the values, so the int8 HardNet is quantised from one
    batch of random patches (seconds), and the real network's models need not exist yet."""
    _without_telemetry()
    import nncf

    from .inference import fold_batchnorm

    torch.manual_seed(0)
    width, height = CALIBRATION_SIZE
    gray = torch.rand(1, 1, height, width)
    patches = torch.rand(CALIBRATION_KEYPOINTS, 1, PATCH_SIZE, PATCH_SIZE)
    network = fold_batchnorm(DALF())
    dense, hardnet = _float_models(network, gray, patches[:8])
    _, quantisable = _float_models(network, gray, patches[:8])  # a copy of its own to quantise
    calibration = nncf.Dataset([patches[:CALIBRATION_PATCH_BATCH].numpy()])
    int8_hardnet = _quantised(quantisable, calibration, subset_size=1, ignored_scope=_float_hardnet_layers(quantisable))
    float32, int8 = _compile(dense, hardnet, threads), _compile(dense, int8_hardnet, threads)
    best = {"float32-openvino": float("inf"), "int8-hardnet": float("inf")}
    for round_ in range(rounds + 1):  # interleaved, so a noisy moment hits both alike
        for name, compiled in (("float32-openvino", float32), ("int8-hardnet", int8)):
            start = time.perf_counter()
            compiled.dense(gray)
            compiled.hardnet(patches)
            if round_ > 0:
                best[name] = min(best[name], time.perf_counter() - start)
    return best


def probe_seconds_apart(threads: int, rounds: int = 2) -> dict[str, float]:
    """``probe_seconds`` in a child process. A process that has quantised the random network
    with NNCF and run it was left crashing (SIGSEGV) on its next SIGINT, so Ctrl-C in a
    command that happened to tune this machine would kill it instead of stopping it
    cleanly; the child takes that state with it. Its standard error (NNCF's progress) is the
    user's; its answer comes back as JSON on standard output."""
    command = [sys.executable, "-m", "dalf_model.openvino_runtime", str(threads), str(rounds)]
    try:
        done = subprocess.run(command, stdout=subprocess.PIPE, check=True, timeout=600)
        return {str(name): float(seconds) for name, seconds in json.loads(done.stdout).items()}
    except (OSError, subprocess.SubprocessError, ValueError, AttributeError) as err:
        logger.warning("could not time DALF on OpenVINO here (%s); auto leaves its precisions out", err)
        return {}


if __name__ == "__main__":  # the child of ``probe_seconds_apart``
    with contextlib.redirect_stdout(sys.stderr):
        answer = probe_seconds(int(sys.argv[1]), int(sys.argv[2]))
    print(json.dumps(answer))
