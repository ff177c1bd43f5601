"""Pictures of benchmark results: Accuracy@K curves and a retrieval grid like the paper's."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dalf_model.image_io import load_image

from ..atomic import write_atomically
from .metrics import K_MAX

GREEN, RED, BLACK = (40, 170, 60), (210, 40, 40), (0, 0, 0)
THUMB, BORDER, MAX_ROWS, MAX_RESULTS = 112, 5, 10, 8


def plot_accuracy_curves(results, path: Path) -> None:
    """One curve per method and encoding, K on the x-axis, Accuracy@K in percent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    ks = np.arange(1, K_MAX + 1)
    for i, result in enumerate(results):
        colour = f"C{i}"
        for encoding, style in (("paper", "-"), ("tfidf", "--"), ("sqrt-tfidf", ":")):
            if encoding in result.encodings:
                r = result.encodings[encoding]
                ax.plot(ks, r.accuracy_at_k, style, color=colour, marker="o" if style == "-" else None,
                        markersize=3, label=f"{result.name} ({encoding}), AUC {r.auc:.2f}%")
    ax.set_xlabel("K")
    ax.set_ylabel("Accuracy@K (%): found of min(K, relevant views)")
    ax.set_xticks(ks)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Deformable-object retrieval")
    fig.tight_layout()
    write_atomically(path, lambda tmp: fig.savefig(tmp, format="png"), suffix=".png")
    plt.close(fig)


def _thumbnail(path: Path, colour: tuple[int, int, int] | None) -> np.ndarray:
    image = load_image(path)
    if image.dtype != np.uint8:
        image = (image / 257).astype(np.uint8)
    height, width = image.shape[:2]
    scale = (THUMB - 2 * BORDER) / max(height, width)
    small = cv2.resize(image, (max(1, round(width * scale)), max(1, round(height * scale))), interpolation=cv2.INTER_AREA)
    tile = np.full((THUMB, THUMB, 3), 255 if colour is None else colour, np.uint8)
    y, x = (THUMB - small.shape[0]) // 2, (THUMB - small.shape[1]) // 2
    if colour is not None:
        tile[BORDER:-BORDER, BORDER:-BORDER] = 255
    tile[y : y + small.shape[0], x : x + small.shape[1]] = small
    return tile


def _no_more_views() -> np.ndarray:
    """The tile of a slot beyond the query's relevant views: light grey, saying so."""
    tile = np.full((THUMB, THUMB, 3), 232, np.uint8)
    for line, text in enumerate(("no more", "views")):
        size = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0]
        cv2.putText(tile, text, ((THUMB - size[0]) // 2, THUMB // 2 - 4 + 16 * line), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (110, 110, 110), 1, cv2.LINE_AA)
    return tile


def plot_retrievals(dataset, result, encoding: str, path: Path) -> None:
    """A row per query: the query, then its top results framed green (same object) or red;
    a grey "no more views" tile where the object has fewer relevant images than the row has slots."""
    queries = dataset.queries
    if len(queries) > MAX_ROWS:
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, MAX_ROWS).round().astype(int)]
    slots = min(MAX_RESULTS, max(len(dataset.relevant(q)) for q in queries))
    rows = []
    for query in queries:
        relevant = len(dataset.relevant(query))
        ranking = result.encodings[encoding].rankings[query]
        tiles = [_thumbnail(dataset.entries[query].path, None), np.full((THUMB, THUMB // 4, 3), 255, np.uint8)]
        for slot in range(slots):
            if slot >= relevant:
                tiles.append(_no_more_views())
            else:
                key = ranking[slot]
                same = dataset.labels[key] == dataset.labels[query]
                tiles.append(_thumbnail(dataset.entries[key].path, GREEN if same else RED))
        rows.append(np.hstack(tiles))
    title = f"{result.name} ({encoding}): query | top results (green: same object, red: other; grey: it has no more views)"
    width = max(rows[0].shape[1], cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] + 12)  # the title never cut
    rows = [np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0)), constant_values=255) for row in rows]
    header = np.full((28, width, 3), 255, np.uint8)
    cv2.putText(header, title, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, BLACK, 1, cv2.LINE_AA)
    spacer = np.full((6, width, 3), 255, np.uint8)
    grid = np.vstack([header] + [part for row in rows for part in (row, spacer)])

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: cannot write")

    write_atomically(path, write, suffix=".png")
