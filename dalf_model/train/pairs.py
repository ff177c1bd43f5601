"""Synthetic training pairs with a dense ground-truth flow, from any folder of images.

DALF trains without labels (paper sec. 4, ``docs/dalf_architecture.md`` section 7): image A
is a crop of a photo, image B is A after a random homography, a random thin-plate-spline
(TPS) warp and a random photometric change, and the flow says where every pixel of A went.

How the flow is made exact: B is *defined* by its backward map ``G = H^-1 o T``, where
``T`` is a TPS in B's frame (control points on a grid, moved at random) and ``H`` the
homography, so ``B(q) = A(G(q))`` is one ``cv2.remap``. The forward map ``F = G^-1`` is then
solved per pixel of A, ``T(F(p)) = H(p)``, by Newton's method with the TPS's analytic
Jacobian, to a residual far below a pixel. Hence ``B(p + flow(p)) = A(p)`` up to bilinear
interpolation on every valid pixel. B is sampled from a copy of the photo wider than A's
crop, so that what moves into B's frame is real content, not black borders.

Images match the network's input (``image_io.to_gray_tensor``): the mean of RGB in [0, 1].
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..errors import DALFError
from ..image_io import load_image, to_gray_tensor

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
MASK_SUFFIX = ".mask.png"  # object masks beside images (dalf_retrieval's convention) are not photos
CONTEXT = 1.5  # the cached copy of each photo is this much larger than the crop (B's surroundings)
PEAK_FRACTION = 0.6  # difficulty reaches 1 at this fraction of training (paper sec. 4)
NEWTON_STEPS = 12  # at most; the TPS inverse converges in about 4
NEWTON_TOLERANCE = 1e-3  # pixels; a pixel of A whose inverse does not converge is invalid
EDGE = 1e-6  # pixels; float rounding at B's border does not make a pixel invalid


class TrainingDataError(DALFError):
    """The training images cannot be found or read."""


@dataclass(frozen=True)
class Perturbations:
    """Largest perturbation of each kind, reached at difficulty 1 (all scale linearly).

    Translation, perspective and TPS displacement are in units of half the crop's longer
    side, so they mean the same at any training size.
    """

    rotation_deg: float = 45.0
    log_scale: float = math.log(1.4)  # zoom in or out by up to 1.4x
    perspective: float = 0.3  # projective row of the homography
    translation: float = 0.1
    tps_displacement: float = 0.08  # each TPS control point moves by up to this much
    tps_grid: int = 4  # TPS control points per side of B's frame
    brightness: float = 0.2  # added, in [0, 1] intensity
    log_contrast: float = math.log(1.6)
    log_gamma: float = math.log(1.8)
    blur_sigma: float = 1.5  # pixels
    noise_std: float = 0.03
    photometric: bool = True  # False: B differs from A by geometry only (for tests)


class Pair(NamedTuple):
    """One training pair, numpy arrays of the crop's size H x W."""

    a: np.ndarray  # H x W float32 in [0, 1]
    b: np.ndarray  # H x W float32 in [0, 1]
    flow: np.ndarray  # H x W x 2 float32 (dx, dy): pixel (x, y) of A lies at (x + dx, y + dy) in B
    valid: np.ndarray  # H x W bool: the pixel of A lands inside B


class PairBatch(NamedTuple):
    """A batch of pairs as tensors, the layout the network and losses take."""

    a: torch.Tensor  # N x 1 x H x W float32
    b: torch.Tensor  # N x 1 x H x W float32
    flow: torch.Tensor  # N x H x W x 2 float32
    valid: torch.Tensor  # N x H x W bool


def difficulty_at(step: int, total: int, start: float = 0.0) -> float:
    """Difficulty for a training step: linear from ``start`` at step 0 to 1 at 60% of
    ``total`` steps, then 1 (the paper's curriculum)."""
    if total <= 0:
        raise ValueError(f"total steps must be positive, got {total}")
    progress = min(max(step / (PEAK_FRACTION * total), 0.0), 1.0)
    return start + (1.0 - start) * progress


class ThinPlateSpline:
    """A 2-D TPS ``R^2 -> R^2`` through given control points, with its Jacobian.

    Evaluation loops over the few control points on whole coordinate vectors, which keeps
    the temporaries at one value per pixel (a dense N x K array was ten times slower).
    """

    def __init__(self, controls: np.ndarray, targets: np.ndarray) -> None:
        """Fit the spline mapping ``controls`` (K x 2) exactly onto ``targets`` (K x 2)."""
        k = len(controls)
        sq_dist = ((controls[:, None, :] - controls[None, :, :]) ** 2).sum(-1)
        system = np.zeros((k + 3, k + 3))
        system[:k, :k] = sq_dist * np.log(np.maximum(sq_dist, 1e-300))  # U(r) = r^2 log r^2
        system[:k, k:] = np.c_[np.ones(k), controls]
        system[k:, :k] = system[:k, k:].T
        rhs = np.zeros((k + 3, 2))
        rhs[:k] = targets
        solution = np.linalg.solve(system, rhs)
        self.controls = controls
        self.weights, self.affine = solution[:k], solution[k:]

    def evaluate(self, points: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """The mapped N x 2 points and, if asked, the Jacobian as N x 4
        ``(d out_x/dx, d out_x/dy, d out_y/dx, d out_y/dy)``."""
        x, y = points[:, 0], points[:, 1]
        out = self.affine[0] + points @ self.affine[1:]
        jac = np.tile(self.affine[1:].T.ravel(), (len(points), 1)) if jacobian else None
        for (cx, cy), (wx, wy) in zip(self.controls, self.weights):
            dx, dy = x - cx, y - cy
            sq_dist = dx * dx + dy * dy
            log = np.log(np.maximum(sq_dist, 1e-300))
            radial = sq_dist * log
            out[:, 0] += wx * radial
            out[:, 1] += wy * radial
            if jac is not None:
                slope = 2.0 * (log + 1.0)  # dU/dx_j = slope * d_j, which tends to 0 at the control point
                slope[sq_dist < 1e-24] = 0.0
                sx, sy = slope * dx, slope * dy
                jac[:, 0] += wx * sx
                jac[:, 1] += wx * sy
                jac[:, 2] += wy * sx
                jac[:, 3] += wy * sy
        return out, jac

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """The mapped N x 2 points."""
        return self.evaluate(points)[0]

    def invert(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points x with ``T(x) = targets`` by Newton's method; also each point's remaining
        error ``|T(x) - target|`` (max norm) and whether the Jacobian there is positive (an
        orientation-preserving, unfolded warp)."""
        points = 2 * targets - self(targets)  # first-order inverse as the start
        for _ in range(NEWTON_STEPS + 1):
            mapped, jac = self.evaluate(points, jacobian=True)
            residual = mapped - targets
            det = jac[:, 0] * jac[:, 3] - jac[:, 1] * jac[:, 2]
            if np.abs(residual).max() < 1e-7:
                break
            safe = np.where(np.abs(det) > 1e-12, det, 1e-12)
            points[:, 0] -= (jac[:, 3] * residual[:, 0] - jac[:, 1] * residual[:, 1]) / safe
            points[:, 1] -= (jac[:, 0] * residual[:, 1] - jac[:, 2] * residual[:, 0]) / safe
        return points, np.abs(residual).max(axis=1), det > 0


@dataclass
class Warp:
    """B's geometry relative to A: ``B(q) = A(H^-1(T(q)))``, all in pixels of the crop.

    ``T`` works in normalised units (the crop's centre at 0, half its longer side 1, see
    ``_units``), so that its magnitudes mean the same at any training size.
    """

    size: tuple[int, int]  # (height, width)
    homography: np.ndarray  # 3 x 3, A pixels -> intermediate pixels
    tps: ThinPlateSpline  # B units -> intermediate units

    def _units(self) -> tuple[float, float, float]:
        """(centre x, centre y, unit length) in pixels."""
        height, width = self.size
        return (width - 1) / 2, (height - 1) / 2, max(width - 1, height - 1) / 2

    def backward_map(self) -> tuple[np.ndarray, np.ndarray]:
        """For every pixel of B, the (x, y) of A it shows, as cv2.remap maps (float32)."""
        height, width = self.size
        cx, cy, half = self._units()
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
        units = np.stack([(xs.ravel() - cx) / half, (ys.ravel() - cy) / half], axis=1)
        moved = self.tps(units) * half + (cx, cy)
        homogeneous = np.c_[moved, np.ones(len(moved))] @ np.linalg.inv(self.homography).T
        w = homogeneous[:, 2]
        behind = w <= 1e-9  # beyond the horizon of H^-1: no pixel of A
        points = homogeneous[:, :2] / np.where(behind, 1.0, w)[:, None]
        points[behind] = -1e6
        return (
            points[:, 0].reshape(height, width).astype(np.float32),
            points[:, 1].reshape(height, width).astype(np.float32),
        )

    def forward_flow(self) -> tuple[np.ndarray, np.ndarray]:
        """Flow A -> B (H x W x 2 float32) and the pixels of A that land inside B (bool)."""
        height, width = self.size
        cx, cy, half = self._units()
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
        grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
        homogeneous = np.c_[grid, np.ones(len(grid))] @ self.homography.T
        w = homogeneous[:, 2]
        ahead = w > 1e-9
        moved = homogeneous[:, :2] / np.where(ahead, w, 1.0)[:, None]
        units, residual, unfolded = self.tps.invert((moved - (cx, cy)) / half)
        position = units * half + (cx, cy)
        inside = (
            (position[:, 0] > -EDGE)
            & (position[:, 0] < width - 1 + EDGE)
            & (position[:, 1] > -EDGE)
            & (position[:, 1] < height - 1 + EDGE)
        )
        valid = ahead & unfolded & (residual * half < NEWTON_TOLERANCE) & inside
        flow = np.where(valid[:, None], position - grid, 0.0)
        return flow.reshape(height, width, 2).astype(np.float32), valid.reshape(height, width)


def random_warp(size: tuple[int, int], difficulty: float, rng: np.random.Generator, limits: Perturbations) -> Warp:
    """A random homography and TPS whose magnitudes scale with ``difficulty`` in [0, 1];
    difficulty 0 gives the identity."""
    height, width = size
    cx, cy, half = (width - 1) / 2, (height - 1) / 2, max(width - 1, height - 1) / 2

    def spread(limit: float, shape: tuple[int, ...] = ()) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, shape) * limit * difficulty

    angle = math.radians(float(spread(limits.rotation_deg)))
    scale = math.exp(float(spread(limits.log_scale)))
    tx, ty = spread(limits.translation, (2,))
    px, py = spread(limits.perspective, (2,))
    similarity = np.array(
        [
            [scale * math.cos(angle), -scale * math.sin(angle), tx],
            [scale * math.sin(angle), scale * math.cos(angle), ty],
            [0.0, 0.0, 1.0],
        ]
    )
    projective = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [px, py, 1.0]])
    to_units = np.array([[1 / half, 0, -cx / half], [0, 1 / half, -cy / half], [0, 0, 1]])
    homography = np.linalg.inv(to_units) @ similarity @ projective @ to_units

    n = limits.tps_grid
    gx, gy = np.meshgrid(np.linspace(-cx / half, cx / half, n), np.linspace(-cy / half, cy / half, n))
    controls = np.stack([gx.ravel(), gy.ravel()], axis=1)
    targets = controls + spread(limits.tps_displacement, controls.shape)
    return Warp(size, homography, ThinPlateSpline(controls, targets))


def photometric_change(
    image: np.ndarray, difficulty: float, rng: np.random.Generator, limits: Perturbations
) -> np.ndarray:
    """Blur, gamma, contrast, brightness and noise, each of random strength scaled by
    ``difficulty``; values stay in [0, 1]."""
    if not limits.photometric:
        return image
    sigma = rng.uniform(0.0, limits.blur_sigma * difficulty)
    out = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0.1 else image
    out = np.clip(out, 0.0, 1.0) ** math.exp(rng.uniform(-1, 1) * limits.log_gamma * difficulty)
    mean = float(out.mean())
    out = (out - mean) * math.exp(rng.uniform(-1, 1) * limits.log_contrast * difficulty) + mean
    out = out + rng.uniform(-1, 1) * limits.brightness * difficulty
    out = out + rng.normal(0.0, limits.noise_std * difficulty, out.shape)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def make_pair(
    source: np.ndarray,
    size: tuple[int, int],
    difficulty: float,
    rng: np.random.Generator,
    limits: Perturbations = Perturbations(),
) -> Pair:
    """A pair from a gray float32 ``source`` at least ``size`` (height, width) large: A is
    a random crop, B is sampled from the whole source through the random warp."""
    height, width = size
    if source.shape[0] < height or source.shape[1] < width:
        raise ValueError(f"source of {source.shape[1]} x {source.shape[0]} is smaller than the crop {width} x {height}")
    top = int(rng.integers(0, source.shape[0] - height + 1))
    left = int(rng.integers(0, source.shape[1] - width + 1))
    a = np.ascontiguousarray(source[top : top + height, left : left + width])
    warp = random_warp(size, difficulty, rng, limits)
    map_x, map_y = warp.backward_map()
    b = cv2.remap(source, map_x + left, map_y + top, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    flow, valid = warp.forward_flow()
    return Pair(a, photometric_change(b, difficulty, rng, limits), flow, valid)


def image_files(folder: str | os.PathLike) -> list[Path]:
    """Every image file under ``folder`` (recursive, case-insensitive suffixes, masks
    excluded), sorted so that a seed means the same pairs on every machine."""
    root = Path(folder)
    if not root.is_dir():
        raise TrainingDataError(f"{root}: not a folder of training images")
    files = [
        p
        for p in root.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.lower().endswith(MASK_SUFFIX)
    ]
    if not files:
        raise TrainingDataError(f"{root}: no images ({', '.join(IMAGE_SUFFIXES)}) found for training")
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def prepare_source(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Decode a photo as the network sees it (gray in [0, 1]) and resize it so that its
    shorter side is ``CONTEXT`` times the crop's longer side: the crop then covers a good
    part of the photo, with surroundings left for B."""
    gray = to_gray_tensor(load_image(path))[0, 0].numpy()
    target = math.ceil(CONTEXT * max(size))
    factor = target / min(gray.shape)
    shape = (max(target, round(gray.shape[1] * factor)), max(target, round(gray.shape[0] * factor)))
    return cv2.resize(gray, shape, interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)


class SyntheticPairs(IterableDataset):
    """Batches of synthetic pairs for steps ``start_step`` .. ``total_steps - 1``.

    Batch ``step`` depends on (``seed``, ``step``) only, so a resumed run sees the batches
    the interrupted one would have, and DataLoader workers (``batch_size=None``) split the
    steps between them. Photos are decoded once, at construction, and kept small in memory
    (about ``(1.5 * crop side)^2 * 4`` bytes each); unreadable files are skipped with a
    warning.
    """

    def __init__(
        self,
        folder: str | os.PathLike,
        total_steps: int,
        size: tuple[int, int] = (256, 256),
        batch_size: int = 8,
        seed: int = 0,
        start_step: int = 0,
        start_difficulty: float = 0.0,
        limits: Perturbations = Perturbations(),
    ) -> None:
        super().__init__()
        self.total_steps, self.size, self.batch_size = total_steps, size, batch_size
        self.seed, self.start_step, self.start_difficulty, self.limits = seed, start_step, start_difficulty, limits
        self.sources: list[np.ndarray] = []
        for path in image_files(folder):
            try:
                self.sources.append(prepare_source(path, size))
            except DALFError as err:
                logger.warning("skipping a training image: %s", err)
        if not self.sources:
            raise TrainingDataError(f"{Path(folder)}: none of its images could be read for training")

    def __len__(self) -> int:
        return max(self.total_steps - self.start_step, 0)

    def pairs(self, step: int) -> list[Pair]:
        """The pairs of a training step, at that step's difficulty."""
        rng = np.random.default_rng([self.seed, step])
        difficulty = difficulty_at(step, self.total_steps, self.start_difficulty)
        chosen = rng.integers(0, len(self.sources), self.batch_size)
        return [make_pair(self.sources[i], self.size, difficulty, rng, self.limits) for i in chosen]

    def batch(self, step: int) -> PairBatch:
        """The pairs of a training step as one batch of tensors."""
        pairs = self.pairs(step)
        return PairBatch(
            torch.from_numpy(np.stack([p.a for p in pairs]))[:, None],
            torch.from_numpy(np.stack([p.b for p in pairs]))[:, None],
            torch.from_numpy(np.stack([p.flow for p in pairs])),
            torch.from_numpy(np.stack([p.valid for p in pairs])),
        )

    def __iter__(self) -> Iterator[PairBatch]:
        worker = get_worker_info()
        first, stride = (0, 1) if worker is None else (worker.id, worker.num_workers)
        for step in range(self.start_step + first, self.total_steps, stride):
            yield self.batch(step)
