"""The smooth deformations the dataset generator bends its sheets with (``synth`` for the
default preset, ``hard`` for the hard one): a thin-plate spline and soft folds."""

from __future__ import annotations

import numpy as np


def tps_field(controls: np.ndarray, offsets: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Thin-plate spline through ``controls`` (n x 2) with values ``offsets`` (n x 2),
    evaluated at ``points`` (m x 2)."""
    def kernel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
        return np.where(d2 > 0, 0.5 * d2 * np.log(d2 + 1e-12), 0.0)

    n = len(controls)
    system = np.zeros((n + 3, n + 3))
    system[:n, :n] = kernel(controls, controls)
    system[:n, n] = 1
    system[:n, n + 1 :] = controls
    system[n, :n] = 1
    system[n + 1 :, :n] = controls.T
    rhs = np.zeros((n + 3, 2))
    rhs[:n] = offsets
    weights = np.linalg.solve(system, rhs)
    affine = np.column_stack([np.ones(len(points)), points])
    return kernel(points, controls) @ weights[:n] + affine @ weights[n:]


def fold_height(u: np.ndarray, v: np.ndarray, rng: np.random.Generator, strength: float, scale: float) -> np.ndarray:
    """A height field of a few soft creases across the sheet (sheet pixel units)."""
    height = np.zeros_like(u)
    for _ in range(rng.integers(1, 4)):
        angle = rng.uniform(0, np.pi)
        centre = rng.uniform(-0.3, 0.3) * scale
        width = rng.uniform(0.08, 0.25) * scale
        distance = np.cos(angle) * u + np.sin(angle) * v - centre
        height += rng.choice([-1, 1]) * strength * scale * 0.06 * np.exp(-((distance / width) ** 2))
    return height
