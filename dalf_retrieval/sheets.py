"""Contact sheets: a picture of a group's images side by side, so that a person sees at a
glance whether a group holds one object (``dalf-retrieve groups --sheets``)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

TILE = 160  # pixels of a tile's longer side
MOST = 48  # images a sheet shows (a larger group: its first ones, and the count)


def sheet(paths: list[str]) -> np.ndarray:
    """The images of ``paths`` as tiles of a grid (BGR); an unreadable one is a grey tile."""
    shown = paths[:MOST]
    columns = min(8, len(shown))
    rows = math.ceil(len(shown) / columns)
    canvas = np.full((rows * (TILE + 4) + 4, columns * (TILE + 4) + 4, 3), 255, np.uint8)
    for n, path in enumerate(shown):
        image = cv2.imread(path, cv2.IMREAD_COLOR)
        tile = np.full((TILE, TILE, 3), 200, np.uint8)
        if image is not None:
            scale = TILE / max(image.shape[:2])
            small = cv2.resize(image, (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)
            tile[: small.shape[0], : small.shape[1]] = small
        y, x = 4 + (n // columns) * (TILE + 4), 4 + (n % columns) * (TILE + 4)
        canvas[y : y + TILE, x : x + TILE] = tile
    if len(paths) > MOST:
        cv2.putText(canvas, f"+{len(paths) - MOST} more", (8, canvas.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 200), 2)
    return canvas


def write_sheets(groups: list[list[str]], folder: Path) -> list[Path]:
    """A sheet per group into ``folder`` (``group_0001.jpg``, ... in the groups' order)."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for n, paths in enumerate(groups, 1):
        target = folder / f"group_{n:04d}.jpg"
        if not cv2.imwrite(str(target), sheet(paths), [cv2.IMWRITE_JPEG_QUALITY, 85]):
            raise OSError(f"{target}: could not be written")
        written.append(target)
    return written
