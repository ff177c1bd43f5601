"""Distractors added to a benchmark's database: many images of the dataset's kind that show
no query object, so that accuracy is measured among thousands of unrelated images, as in a
user's collection, and not among a few hundred, where a shortlist of 100 holds a third of it.

Each distractor is a sheet in a scene, drawn as the dataset's own views are (the hard
preset: bent and tilted in a cluttered scene; the default: deformed over a background), but
the sheet is cut from the scene photographs, a random window, turned and colour-shifted,
which no object of either preset uses (objects come from ``synth.OBJECT_PHOTOS`` less the
scenes). Image ``i`` depends only on (seed, i), so a set of 1,000 is the first 1,000 of a set
of 10,000; they are written once into the user cache, and their features are cached as any
dataset's are.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from dalf_model.image_io import load_image
from dalf_model.weights import cache_dir

from ..atomic import write_atomically
from ..results import Progress
from ..scan import ImageEntry
from . import hard
from .dataset import Dataset
from .synth import background_images, photo_tiles, read_packaged_photo, render_view, write_png

GENERATOR_VERSION = 1  # bump when the images drawn change, so that old caches are not reused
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


def _sheet(photos: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """A textured sheet cut from a random window of a scene photograph, turned and tinted."""
    photo = photos[rng.integers(len(photos))]
    height, width = photo.shape[:2]
    side = int(rng.integers(hard.TILE_MIN_SIDE, max(hard.TILE_MIN_SIDE + 1, min(height, width) // 2)))
    aspect = rng.uniform(0.7, 1.4)
    h, w = min(height, int(side * aspect)), min(width, side)
    y, x = rng.integers(0, height - h + 1), rng.integers(0, width - w + 1)
    sheet = np.rot90(photo[y : y + h, x : x + w], k=int(rng.integers(4)))
    tint = rng.uniform(0.75, 1.25, 3)
    return np.clip(sheet.astype(np.float32) * tint, 0, 255).astype(np.uint8)


class _Painter:
    """What drawing a distractor reads (the scene photos, their clutter, the backgrounds),
    loaded once per process."""

    def __init__(self, kind: str, size: tuple[int, int], seed: int) -> None:
        self.kind, self.size, self.seed = kind, size, seed
        self.photos = [read_packaged_photo(*p) for p in hard.SCENE_PHOTOS]
        self.clutter = [t for photo in self.photos for t in photo_tiles(photo, hard.TILE_MIN_SIDE, hard.TILES_PER_SIDE)] if kind == "hard" else []
        self.backgrounds = background_images(size) if kind != "hard" else []

    def draw(self, i: int, path: Path) -> None:
        """Distractor ``i`` at ``path``, with its mask beside it, each written whole (the mask
        first: a run stopped between them draws the image again)."""
        rng = np.random.default_rng([self.seed, 7919, i])
        sheet = _sheet(self.photos, rng)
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
