"""A small built-in image collection made from the photographs scikit-learn ships:
non-overlapping quarters of each photo are the "objects", and each view is rotated and
scaled. Used by the benchmarks and tests; ``dalf-retrieve make-dataset`` builds richer ones."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

PHOTOS = ("china.jpg", "flower.jpg")
CELLS = ((0, 0), (0, 1), (1, 0), (1, 1))  # quarters of a photo


def _view(crop: np.ndarray, index: int, size: tuple[int, int]) -> np.ndarray:
    height, width = crop.shape[:2]
    matrix = cv2.getRotationMatrix2D((width / 2, height / 2), index * 25.0, 1.0 - 0.1 * index)
    warped = cv2.warpAffine(crop, matrix, (width, height), borderMode=cv2.BORDER_REFLECT)
    return cv2.resize(warped, size, interpolation=cv2.INTER_AREA)


def make_sample_collection(
    root: Path, objects_per_photo: int = 3, views: int = 3, size: tuple[int, int] = (256, 192)
) -> list[Path]:
    """Write ``<photo>_<i>/view<j>.png`` (width x height = ``size``); returns the paths."""
    from sklearn.datasets import load_sample_image

    if not 1 <= objects_per_photo <= len(CELLS):
        raise ValueError(f"objects_per_photo must be 1..{len(CELLS)}")
    paths = []
    for name in PHOTOS:
        photo = cv2.cvtColor(load_sample_image(name), cv2.COLOR_RGB2BGR)
        cell_h, cell_w = photo.shape[0] // 2, photo.shape[1] // 2
        for obj in range(objects_per_photo):
            row, col = CELLS[obj]
            crop = photo[row * cell_h : (row + 1) * cell_h, col * cell_w : (col + 1) * cell_w]
            folder = root / f"{Path(name).stem}_{obj}"
            folder.mkdir(parents=True, exist_ok=True)
            for j in range(views):
                path = folder / f"view{j}.png"
                cv2.imwrite(str(path), _view(crop, j, size))
                paths.append(path)
    return sorted(paths)
