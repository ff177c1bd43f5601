"""A tiny image collection for engine tests: objects cut from scikit-learn's photos,
several rotated/scaled views each, 256 x 192 pixels."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from sklearn.datasets import load_sample_image


CELLS = ((0, 0), (0, 1), (1, 0), (1, 1))  # non-overlapping quarters of a photo


def view(crop: np.ndarray, index: int) -> np.ndarray:
    height, width = crop.shape[:2]
    matrix = cv2.getRotationMatrix2D((width / 2, height / 2), index * 25.0, 1.0 - 0.1 * index)
    warped = cv2.warpAffine(crop, matrix, (width, height), borderMode=cv2.BORDER_REFLECT)
    return cv2.resize(warped, (256, 192), interpolation=cv2.INTER_AREA)


def make_collection(root: Path, objects_per_photo: int = 3, views: int = 3) -> list[Path]:
    """Write ``<photo>_<i>/view<j>.png`` files; returns them sorted."""
    paths = []
    for name in ("china.jpg", "flower.jpg"):
        photo = cv2.cvtColor(load_sample_image(name), cv2.COLOR_RGB2BGR)
        for obj in range(objects_per_photo):
            row, col = CELLS[obj]
            crop = photo[row * 213 : row * 213 + 213, col * 320 : col * 320 + 320]
            folder = root / f"{name[:-4]}_{obj}"
            folder.mkdir(parents=True, exist_ok=True)
            for j in range(views):
                path = folder / f"view{j}.png"
                cv2.imwrite(str(path), view(crop, j))
                paths.append(path)
    return sorted(paths)
