"""A picture of verified correspondences: two images side by side under their names, a
divider between them, and a line per match (an even sample of them when there are many)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..atomic import write_atomically
from ..config import MATCH_LINES
from ..errors import RetrievalError

DIVIDER = 6  # pixels between the two images, a gray rule in their middle
CAPTION = 28  # pixels of the band holding the names and the count
FONT, FONT_SCALE = cv2.FONT_HERSHEY_SIMPLEX, 0.5


def _as_bgr(image: np.ndarray) -> np.ndarray:
    """uint8 BGR from the RGB / gray, uint8 / uint16 / float images ``load_image`` gives."""
    if image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR if image.ndim == 2 else cv2.COLOR_RGB2BGR)


def _colours(count: int) -> list[tuple[int, int, int]]:
    """Distinct bright BGR colours, so that crossing lines can be told apart."""
    hues = np.linspace(0, 179, max(count, 1), endpoint=False).astype(np.uint8)
    hsv = np.stack([hues, np.full_like(hues, 230), np.full_like(hues, 255)], axis=1)[None]
    return [tuple(int(c) for c in bgr) for bgr in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]]


def _fitted(text: str, width: int) -> str:
    """``text``, shortened from the left with an ellipsis to fit ``width`` pixels."""
    while len(text) > 4 and cv2.getTextSize(text, FONT, FONT_SCALE, 1)[0][0] > width:
        text = "..." + text[4:]
    return text


def draw_matches(
    image_a: np.ndarray, image_b: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray, path: str | Path,
    names: tuple[str, str] = ("", ""), max_lines: int = MATCH_LINES,
) -> None:
    """Write ``image_a`` and ``image_b`` side by side (tops aligned, ``names`` above them) to a
    PNG at ``path``: every matched keypoint marked, a line from ``xy_a[i]`` to ``xy_b[i]`` for
    at most ``max_lines`` matches evenly spread over them (0: all), and the count."""
    a, b = _as_bgr(image_a), _as_bgr(image_b)
    height = max(a.shape[0], b.shape[0])
    left = a.shape[1] + DIVIDER
    canvas = np.full((CAPTION + height + CAPTION, left + b.shape[1], 3), 255, np.uint8)  # names above, the count below
    canvas[CAPTION : CAPTION + a.shape[0], : a.shape[1]] = a
    canvas[CAPTION : CAPTION + b.shape[0], left:] = b
    canvas[:, a.shape[1] + DIVIDER // 2 - 1 : a.shape[1] + DIVIDER // 2 + 1] = 128  # a gray rule: white images still part
    points_a = np.asarray(xy_a, np.float32).reshape(-1, 2) + np.array([0, CAPTION], np.float32)
    points_b = np.asarray(xy_b, np.float32).reshape(-1, 2) + np.array([left, CAPTION], np.float32)
    count = len(points_a)
    drawn = np.arange(count) if not max_lines or count <= max_lines else np.linspace(0, count - 1, max_lines).round().astype(int)
    order = drawn[np.argsort(points_a[drawn, 1], kind="stable")]  # colours run top to bottom of the first image
    for p, q in zip(points_a, points_b):
        for point in (p, q):
            cv2.circle(canvas, tuple(int(v) for v in np.round(point)), 2, (40, 220, 40), -1, cv2.LINE_AA)
    for i, colour in zip(order, _colours(len(order))):
        cv2.line(canvas, tuple(int(v) for v in np.round(points_a[i])), tuple(int(v) for v in np.round(points_b[i])), colour, 1, cv2.LINE_AA)
    label = f"{count} verified match{'' if count == 1 else 'es'}" + (f" ({len(drawn)} drawn)" if len(drawn) < count else "")
    cv2.putText(canvas, _fitted(names[0], a.shape[1] - 12), (6, 19), FONT, FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, _fitted(names[1], b.shape[1] - 12), (left + 6, 19), FONT, FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, _fitted(label, canvas.shape[1] - 12), (6, CAPTION + height + 19), FONT, FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    target = Path(path)

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), canvas):
            raise RetrievalError(f"{target}: could not write the picture")

    write_atomically(target, write, suffix=".png")
