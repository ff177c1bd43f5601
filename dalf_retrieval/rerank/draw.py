"""A picture of verified correspondences: two images side by side, a line per match."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..atomic import write_atomically
from ..errors import RetrievalError

LINE_COLOUR = (40, 220, 40)  # BGR


def _as_bgr(image: np.ndarray) -> np.ndarray:
    """uint8 BGR from the RGB / gray, uint8 / uint16 / float images ``load_image`` gives."""
    if image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR if image.ndim == 2 else cv2.COLOR_RGB2BGR)


def draw_matches(
    image_a: np.ndarray, image_b: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray, path: str | Path
) -> None:
    """Write ``image_a`` and ``image_b`` side by side (tops aligned) to a PNG at ``path``,
    with a line from ``xy_a[i]`` to ``xy_b[i]`` for every match and the count in a corner."""
    a, b = _as_bgr(image_a), _as_bgr(image_b)
    height = max(a.shape[0], b.shape[0])
    canvas = np.zeros((height, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] :] = b
    offset = np.array([a.shape[1], 0], np.float32)
    for p, q in zip(np.asarray(xy_a, np.float32), np.asarray(xy_b, np.float32) + offset):
        cv2.line(canvas, tuple(int(v) for v in np.round(p)), tuple(int(v) for v in np.round(q)), LINE_COLOUR, 1, cv2.LINE_AA)
        cv2.circle(canvas, tuple(int(v) for v in np.round(p)), 2, LINE_COLOUR, -1)
        cv2.circle(canvas, tuple(int(v) for v in np.round(q)), 2, LINE_COLOUR, -1)
    label = f"{len(xy_a)} verified matches"
    (width, text_height), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)
    cv2.rectangle(canvas, (0, 0), (width + 16, text_height + 16), (0, 0, 0), -1)
    cv2.putText(canvas, label, (8, text_height + 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    target = Path(path)

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), canvas):
            raise RetrievalError(f"{target}: could not write the picture")

    write_atomically(target, write, suffix=".png")
