"""Idle PyTorch threads sleep rather than spin, so that OpenVINO's threads get the cores.

Why: PyTorch's OpenMP threads keep spinning for a while after each operation, by default.
On OpenVINO precisions an extraction alternates between the two runtimes (OpenVINO's
networks, PyTorch's sampling and warp between them), and OpenVINO's own thread pool then
shares the cores with spinning threads: on a 2-core AMD EPYC an extraction with the
float32 backbone on OpenVINO took 1.01 s with spinning and 0.72 s without, and PyTorch's
own float32 path was no slower without (0.94 against 0.98 s). The OpenMP runtime reads the
policy once, when PyTorch is loaded, so this only acts if it runs before ``import torch``;
a policy the user set is kept.
"""

from __future__ import annotations

import os
import sys

WAIT_POLICY = "OMP_WAIT_POLICY"


def let_idle_threads_sleep() -> None:
    """Ask OpenMP for sleeping idle threads unless PyTorch is loaded already (too late) or
    the user chose a policy."""
    if "torch" not in sys.modules:
        os.environ.setdefault(WAIT_POLICY, "PASSIVE")
