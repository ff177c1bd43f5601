"""The backbone and the polar HardNet compiled by OpenVINO, in float32 or int8.

Why: the two networks are nearly all of an extraction's arithmetic (the README's profile),
and OpenVINO's CPU plugin runs them faster than PyTorch: on a 2-core AMD EPYC (AVX2, one
thread) float32 took the backbone from 0.62 to 0.41 s at 640x480 and the HardNet from 1.46
to 0.81 s for 1,024 patches, and int8 to 0.24 and 0.48 s. Precisions (``NETWORKS_OF``):
"float32-openvino" converts both as they are (float32's features up to rounding),
"int8-hardnet" quantises the HardNet but its first and last layers, "int8" the backbone too
but its heat map's path; ``auto`` may pick any of them where ``tuning`` timed it fastest.
int8 comes from post-training
quantisation (NNCF, with its full bias correction: the fast one left the HardNet's output at
a median cosine of 0.95 to float32's, the full one 0.994), calibrated on the photographs
bundled with scikit-image and scikit-learn (the demo's textures) and the polar patches the
float32 network cuts from them. "int8-hardnet" keeps float32's keypoints, "int8" keeps 98% of
them within 1.5 pixels; both retrieve within the benchmark's noise of float32 (docs/speed.md).
Which operations stay float32 was chosen by measurement (``_float_hardnet_parts``,
``_float_backbone_parts``): quantising all of them moved the keypoints and lost 2-4 AUC on
whole photos of small objects in clutter.

The models are kept in the user cache as OpenVINO IR, one per network and precision,
keyed by the network's parameters and the library versions: quantising takes under a
minute per network, once (int8 and int8-hardnet share their HardNet).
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
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from functools import cached_property, partial
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import DALFError
from .network import DALF, DETECTION_THRESHOLD, DenseOutput, detect
from .timing import fastest_seconds
from .warper import PATCH_SIZE
from .weights import cache_dir

logger = logging.getLogger(__name__)

CALIBRATION_SIZE = (640, 480)  # width, height of the calibration photographs
CALIBRATION_PATCH_BATCH = 256  # polar patches per calibration sample of the HardNet
CALIBRATION_KEYPOINTS = 1024
RUNTIME_FORMAT = 5  # of the cached models: a change re-quantises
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
    extracts on several), and the calls take turns: each already runs on every thread it was
    compiled for, and two at once on the same cores were slower (the service with two query
    workers answered 1.92 queries/s without turns, 2.05-2.09 with them)."""

    def __init__(self, dense, hardnet) -> None:
        self._models = {"dense": dense, "hardnet": hardnet}
        self._local = threading.local()
        self._turn = threading.Lock()

    def _run(self, which: str, inputs: np.ndarray) -> list[np.ndarray]:
        requests = self._local.__dict__.setdefault("requests", {})
        if which not in requests:
            requests[which] = self._models[which].create_infer_request()
        with self._turn:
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
            patches = network.polar_patches(gray, dense, keypoints)
            batches += [chunk.numpy() for chunk in patches.split(CALIBRATION_PATCH_BATCH)]
    return batches


NETWORKS_OF = {  # precision -> (backbone, HardNet)
    "float32-openvino": ("float32", "float32"),
    "int8-hardnet": ("float32", "int8"),
    "int8": ("int8", "int8"),
}


def _float_dense(network: DALF, gray: torch.Tensor):
    """The backbone converted to OpenVINO as it is (float32), traced on ``gray``, for any image size."""
    return _converted(_Dense(network).eval(), gray, (1, 1, -1, -1))


def _float_hardnet(network: DALF, patches: torch.Tensor):
    """The HardNet converted to OpenVINO as it is (float32), traced on ``patches``, for any batch size."""
    return _converted(network.hardnet.float().eval(), patches, (-1, 1, PATCH_SIZE, PATCH_SIZE))


def _converted(module: nn.Module, example: torch.Tensor, shape: tuple[int, ...]):
    import openvino as ov

    with warnings.catch_warnings():  # the conversion traces the network; its notes on tracing are not the user's business
        warnings.simplefilter("ignore")
        return ov.convert_model(module, example_input=example, input=[shape])


class _Calibration:
    """The calibration photos and the float32 network's polar patches of them, made when a
    part to quantise first asks (a cached part never runs the network)."""

    def __init__(self, network: DALF) -> None:
        self.network = network

    @cached_property
    def photos(self) -> list[np.ndarray]:
        return calibration_photos()

    @cached_property
    def patches(self) -> list[np.ndarray]:
        return _calibration_patches(self.network, self.photos)


def _made_part(network: DALF, part: str, precision: str, calibration: _Calibration):
    """One network (``part``: "dense", the backbone, or "hardnet") as an OpenVINO model in
    ``precision`` ("float32", or "int8": quantised on ``calibration``)."""
    if part == "dense":
        width, height = CALIBRATION_SIZE
        name, model, kept_float = "backbone", _float_dense(network, torch.zeros(1, 1, height, width)), _float_backbone_parts
    else:
        name, model, kept_float = "HardNet", _float_hardnet(network, torch.zeros(8, 1, PATCH_SIZE, PATCH_SIZE)), _float_hardnet_parts
    if precision == "float32":
        return model
    import nncf

    logger.warning("quantising DALF's %s to int8 for this machine's OpenVINO (once, under a minute)", name)
    samples = calibration.photos if part == "dense" else calibration.patches
    return _quantised(model, nncf.Dataset(samples), subset_size=len(samples), fast_bias_correction=False,
                      ignored_scope=kept_float(model))


def _float_hardnet_parts(hardnet):
    """What int8 leaves in float32 in the HardNet: the first convolution (one input channel),
    the four radial ones after the angle pooling (the descriptor's own layers), and the
    instance norm and the angle pooling (NNCF would quantise their inputs, the patches and
    the pooled features, although no int8 convolution reads them). Together under 2% of its
    arithmetic. Quantised, they moved the most matches for the least time: the mutual
    nearest neighbours float32 finds between views of the hard preset kept 88% with these
    five convolutions in float32, 90% with the two operations too (docs/speed.md)."""
    import nncf

    convolutions = _convolutions(hardnet)
    return nncf.IgnoredScope(names=convolutions[:1] + convolutions[-4:], types=["MVN", "AvgPool"], validate=False)


def _float_backbone_parts(dense):
    """What int8 leaves in float32 in the backbone: the first convolution, the heat map's
    head (the two full-resolution convolutions that make the logits), the instance norm and
    the upsamplings (NNCF would quantise their inputs, the image and the decoder's maps, on
    the heat map's path). The keypoints then move about as much as under one gray level of
    noise: 98% of float32's stay within 1.5 pixels (95% with every operation int8), while
    83% of the backbone's multiply-adds are still int8 (docs/speed.md)."""
    import nncf

    convolutions = _convolutions(dense)
    head = [name for name in convolutions if "conv_heatmap" in name]
    return nncf.IgnoredScope(names=convolutions[:1] + head, types=["MVN", "Interpolate"], validate=False)


def _convolutions(model) -> list[str]:
    """The names of ``model``'s convolutions, in the order they run."""
    return [op.get_friendly_name() for op in model.get_ordered_ops() if op.get_type_name() == "Convolution"]


def _cached_models(network: DALF, precision: str, directory: Path) -> tuple:
    """``precision``'s backbone and HardNet, each read from ``directory`` if an earlier
    precision made it (int8 and int8-hardnet share their HardNet, float32-openvino and
    int8-hardnet their backbone), else made now and kept there."""
    _without_telemetry()
    calibration = _Calibration(network)
    return tuple(_cached_part(directory / f"{part}-{part_precision}", partial(_made_part, network, part, part_precision, calibration))
                 for part, part_precision in zip(("dense", "hardnet"), NETWORKS_OF[precision]))


def _cached_part(directory: Path, make):
    """The model kept in ``directory``, else ``make()``'s, written there atomically (a
    directory renamed into place; a concurrent writer's copy is as good as ours)."""
    import openvino as ov

    path = directory / "model.xml"
    if path.is_file():
        try:
            return ov.Core().read_model(path)
        except RuntimeError as err:
            logger.warning("the cached OpenVINO model %s cannot be read (%s); converting again", path, err)
    model = make()
    staging = None
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=directory.parent, prefix=".staging-"))
        ov.save_model(model, staging / path.name, compress_to_fp16=False)
        shutil.rmtree(directory, ignore_errors=True)  # an unreadable copy
        os.replace(staging, directory)
    except OSError as err:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if not path.is_file():
            logger.warning("could not keep the OpenVINO model in %s (%s); it will be converted again next time", directory, err)
    return model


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
    dense, hardnet = _cached_models(network, precision, cache_dir() / "openvino" / key)
    return _compile(dense, hardnet, threads or torch.get_num_threads())


def probe_seconds(threads: int, rounds: int = 2) -> dict[str, float]:
    """Seconds each OpenVINO precision (``NETWORKS_OF``) spends in its two networks on this
    CPU: the backbone on a 640x480 image and the HardNet over 1,024 patches (the minimum of
    ``rounds`` after a warm-up). Random weights: speed does not depend on the values, so the
    int8 networks are quantised from one random image and one batch of random patches
    (seconds), and the real network's models need not exist yet."""
    _without_telemetry()
    import nncf

    from .inference import fold_batchnorm

    torch.manual_seed(0)
    width, height = CALIBRATION_SIZE
    gray = torch.rand(1, 1, height, width)
    patches = torch.rand(CALIBRATION_KEYPOINTS, 1, PATCH_SIZE, PATCH_SIZE)
    network = fold_batchnorm(DALF())
    dense, hardnet = _float_dense(network, gray), _float_hardnet(network, patches[:8])
    quantisable = dense.clone(), hardnet.clone()  # copies of their own: quantising changes a model (cloned: converting again took 5 s)
    int8_dense = _quantised(quantisable[0], nncf.Dataset([gray.numpy()]), subset_size=1, ignored_scope=_float_backbone_parts(quantisable[0]))
    calibration = nncf.Dataset([patches[:CALIBRATION_PATCH_BATCH].numpy()])
    int8_hardnet = _quantised(quantisable[1], calibration, subset_size=1, ignored_scope=_float_hardnet_parts(quantisable[1]))
    compiled = {"float32-openvino": _compile(dense, hardnet, threads), "int8-hardnet": _compile(dense, int8_hardnet, threads),
                "int8": _compile(int8_dense, int8_hardnet, threads)}
    return fastest_seconds({name: partial(_both_networks, networks, gray, patches) for name, networks in compiled.items()}, rounds)


def _both_networks(networks: CompiledNetworks, gray: torch.Tensor, patches: torch.Tensor) -> None:
    networks.dense(gray)
    networks.hardnet(patches)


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
