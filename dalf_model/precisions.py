"""DALF's precisions by name, and which of them stand in for which: what an index records
and a query checks, free of PyTorch and OpenVINO (both imported only when a name needs
them: ``auto`` asks this machine's tuning, an OpenVINO precision whether it is installed)."""

from __future__ import annotations

import logging

from .errors import DALFError

logger = logging.getLogger(__name__)

OPENVINO_PRECISIONS = ("float32-openvino", "int8-hardnet", "int8")  # run on OpenVINO (``openvino_runtime.NETWORKS_OF``)
PRECISIONS = ("float32", "bfloat16", *OPENVINO_PRECISIONS)


def check_precision(precision: str) -> str:
    """``precision`` when it names one ("auto" included, left unresolved: resolving measures
    this machine once, which a SIFT index or a configuration check must not wait for)."""
    if precision != "auto" and precision not in PRECISIONS:
        raise DALFError(f"unknown precision {precision!r}; choose auto or one of {', '.join(PRECISIONS)}")
    return precision


def resolve_precision(precision: str) -> str:
    """"auto" -> the fastest on this CPU of the precisions as accurate as float32
    (``tuning.AUTO_PRECISIONS``): float32, bfloat16 where native, float32-openvino and
    int8-hardnet where OpenVINO is installed (docs/speed.md; int8 by name only). An explicit
    precision is checked and returned."""
    if check_precision(precision) == "auto":
        from .tuning import machine_tuning

        return machine_tuning().fastest_precision()
    return precision


SAME_FEATURES = {"float32-openvino": "float32"}  # precisions whose features are another's up to float rounding
WITHOUT_OPENVINO = {**SAME_FEATURES, "int8-hardnet": "float32", "int8": "float32"}  # what an index of these is queried in where OpenVINO is missing


def runnable_precision(precision: str) -> str:
    """``precision``, or the nearest one that runs here: an index built on OpenVINO (what
    ``auto`` picks where it is installed) opens, and is queried in float32, where OpenVINO is
    not installed. int8-hardnet's keypoints are float32's, int8's within 1.5 pixels of them
    for 98%, and their descriptors float32's at a median cosine of 0.999, so the index still
    answers. Only an OpenVINO precision asks whether OpenVINO is installed (its module
    imports PyTorch: seconds a SIFT index would wait for)."""
    if precision not in WITHOUT_OPENVINO:
        return precision
    from .openvino_runtime import INSTALL_HINT, openvino_available

    if not openvino_available():
        if precision not in SAME_FEATURES:
            logger.warning("OpenVINO is not installed: querying this %s index in float32 (keypoints and "
                           "descriptors within int8's rounding; %s for its own)", precision, INSTALL_HINT)
        return WITHOUT_OPENVINO[precision]
    return precision


def same_features(a: str, b: str) -> bool:
    """Whether precisions ``a`` and ``b`` give the same features up to float rounding."""
    return SAME_FEATURES.get(a, a) == SAME_FEATURES.get(b, b)
