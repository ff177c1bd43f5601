"""Distractors added to a benchmark's database: many images of the dataset's kind that show
no query object, so that accuracy is measured among thousands of unrelated images, as in a
user's collection, and not among a few hundred, where a shortlist of 100 holds a third of it.

Each distractor is a sheet in a scene, drawn as the dataset's own views are (the hard
preset: bent and tilted in a cluttered scene; the default: deformed over a background), but
the sheet is printed with a texture made for it (``printed_sheet``: coloured noise at several
scales under shapes, lines and lettering), which no photo of either preset holds: neither
an object's texture nor a window of the scene photographs that the hard preset's views lie
in (a window of those would verify against a query's own background). Image ``i`` depends
only on (seed, i), so a set of 1,000 is the first 1,000 of a set of 10,000; they are written
once into the user cache, and their features are cached as any dataset's are.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from dalf_model.image_io import load_image
from dalf_model.weights import cache_dir

from ..atomic import write_atomically
from ..results import Progress
from ..scan import ImageEntry
from . import hard
from .dataset import Dataset
from .synth import background_images, photo_tiles, read_packaged_photo, render_view, write_png

GENERATOR_VERSION = 2  # bump when the images drawn change, so that old caches are not reused
PREFIX = "extra"  # their keys: extra_00042.png, directly under their folder (each its own object)


def distractor_folder(kind: str, size: tuple[int, int], seed: int) -> Path:
    """Where the distractors of a ``kind`` ("hard" or "default") and frame ``size`` are kept."""
    width, height = size
    return cache_dir() / "benchmark_distractors" / f"{kind}-{width}x{height}-s{seed}-v{GENERATOR_VERSION}"


def dataset_kind(dataset: Dataset) -> tuple[str, tuple[int, int]]:
    """The preset a dataset was made with (a ``views.json`` marks the hard one) and its frame size."""
    kind = "hard" if (dataset.root / hard.VIEWS_FILE).is_file() else "default"
    height, width = load_image(dataset.entries[dataset.database[0]].path).shape[:2]
    return kind, (width, height)


SHEET_SIDES = (128, 320)  # the printed sheet's shorter side, in pixels: the hard preset's tiles' range
FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)
LETTERS = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))


def _coloured_noise(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """RGB uint8 noise summed over octaves (each 0.55 of the last's weight), each channel its own: the
    look of paper, cloth, wood or paint rather than of a photo."""
    image = np.zeros((height, width, 3), np.float32)
    weight = 1.0
    for cells in (2, 4, 8, 16, 32):
        coarse = rng.uniform(-1, 1, (cells, max(2, cells * width // height), 3)).astype(np.float32)
        image += weight * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        weight *= 0.55
    base = rng.uniform(40, 215, 3)
    return np.clip(base + image * rng.uniform(30, 80), 0, 255).astype(np.uint8)


def _colour(rng: np.random.Generator) -> tuple[float, float, float]:
    return tuple(float(c) for c in rng.uniform(0, 255, 3))


def _point(rng: np.random.Generator, image: np.ndarray) -> tuple[int, int]:
    return int(rng.integers(image.shape[1])), int(rng.integers(image.shape[0]))


def printed_sheet(rng: np.random.Generator) -> np.ndarray:
    """A sheet's texture, RGB uint8: coloured noise under random shapes, lines and lettering
    (as a label, a poster or a packaging), different for every ``rng``."""
    side = int(rng.integers(*SHEET_SIDES))
    height, width = (side, int(side * rng.uniform(1.0, 1.5)))[:: 1 if rng.random() < 0.5 else -1]
    sheet = _coloured_noise(height, width, rng)
    for _ in range(int(rng.integers(6, 16))):
        kind, thick = rng.integers(4), int(rng.choice([-1, 1, 2, 4]))
        if kind == 0:
            cv2.rectangle(sheet, _point(rng, sheet), _point(rng, sheet), _colour(rng), thick)
        elif kind == 1:
            cv2.circle(sheet, _point(rng, sheet), int(rng.integers(4, side // 4)), _colour(rng), thick)
        elif kind == 2:
            cv2.line(sheet, _point(rng, sheet), _point(rng, sheet), _colour(rng), max(1, thick))
        else:
            axes = (int(rng.integers(4, side // 3)), int(rng.integers(4, side // 3)))
            cv2.ellipse(sheet, _point(rng, sheet), axes, float(rng.uniform(0, 180)), 0, float(rng.uniform(90, 360)), _colour(rng), thick)
    for _ in range(int(rng.integers(2, 7))):
        text = "".join(rng.choice(LETTERS, int(rng.integers(3, 10))))
        cv2.putText(sheet, text, _point(rng, sheet), int(rng.choice(FONTS)), float(rng.uniform(0.4, 1.6)), _colour(rng),
                    int(rng.integers(1, 3)), cv2.LINE_AA)
    return cv2.GaussianBlur(sheet, (3, 3), 0.7)


class _Painter:
    """What drawing a distractor reads (the scene photos and their clutter, or the
    backgrounds), loaded once per process."""

    def __init__(self, kind: str, size: tuple[int, int], seed: int) -> None:
        self.kind, self.size, self.seed = kind, size, seed
        self.photos = [read_packaged_photo(*p) for p in hard.SCENE_PHOTOS] if kind == "hard" else []
        self.clutter = [t for photo in self.photos for t in photo_tiles(photo, hard.TILE_MIN_SIDE, hard.TILES_PER_SIDE)] if kind == "hard" else []
        self.backgrounds = background_images(size) if kind != "hard" else []

    def draw(self, i: int, path: Path) -> None:
        """Distractor ``i`` at ``path``, with its mask beside it, each written whole (the mask
        first: a run stopped between them draws the image again)."""
        rng = np.random.default_rng([self.seed, 7919, i])
        sheet = printed_sheet(rng)
        if self.kind == "hard":
            image, mask, _ = hard.render_hard_view(sheet, self.photos[rng.integers(len(self.photos))], self.clutter, rng, self.size)
        else:
            background = self.backgrounds[rng.integers(len(self.backgrounds))]
            image, mask = render_view(sheet, background, rng.uniform(0.2, 1.0), rng, self.size)
        for target, pixels in ((path.with_name(path.stem + ".mask.png"), mask), (path, image)):  # each whole or not there
            write_atomically(target, lambda tmp, pixels=pixels: write_png(tmp, pixels), suffix=".png")


_painter: _Painter | None = None  # a worker process's


def _start_worker(kind: str, size: tuple[int, int], seed: int) -> None:
    global _painter
    _painter = _Painter(kind, size, seed)


def _draw_in_worker(job: tuple[int, Path]) -> str:
    _painter.draw(*job)
    return job[1].name


def make_distractors(folder: Path, count: int, kind: str, size: tuple[int, int], seed: int,
                     progress: Progress | None = None) -> list[Path]:
    """The first ``count`` distractors in ``folder`` (image and mask), drawn where missing,
    on every core (a 640x480 one takes about 0.3 s)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{PREFIX}_{i:05d}.png" for i in range(count)]
    missing = [(i, p) for i, p in enumerate(paths) if not p.is_file()]
    workers = min(len(missing) // 8, os.cpu_count() or 1)
    if workers <= 1:
        painter = _Painter(kind, size, seed) if missing else None
        for done, (i, path) in enumerate(missing, 1):
            painter.draw(i, path)
            if progress:
                progress(done, len(missing), path.name)
        return paths
    context = multiprocessing.get_context("spawn")  # never fork a process that may hold torch's threads
    with ProcessPoolExecutor(workers, context, initializer=_start_worker, initargs=(kind, size, seed)) as pool:
        for done, name in enumerate(pool.map(_draw_in_worker, missing, chunksize=16), 1):
            if progress:
                progress(done, len(missing), name)
    return paths


def with_distractors(dataset: Dataset, paths: list[Path]) -> tuple[Dataset, list[ImageEntry]]:
    """``dataset`` with the distractors at ``paths`` in its database (each its own object),
    and their entries (indexed under their own folder)."""
    entries = []
    for path in paths:
        mask = path.with_name(path.stem + ".mask.png")
        entries.append(ImageEntry(path, path.name, path.stem, mask if mask.is_file() else None))
    added = replace(
        dataset,
        entries={**dataset.entries, **{e.key: e for e in entries}},
        database=dataset.database + [e.key for e in entries],
        labels={**dataset.labels, **{e.key: e.key for e in entries}},
    )
    return added, entries
