"""A new user's probe of small objects in other photos (issue 36): every bundled object photo
(``synth.OBJECT_PHOTOS``, 640 px on its longer side) indexed as an object of its own, then
queried with a 0.3x copy of it pasted into a host photo that is not indexed (textures, a
page, the real bag and kanagawa when ../shared has them), once as it is and once tilted 40
degrees about its vertical axis and saved as JPEG 50. Prints, per feature method and kind of
query, how many queries found their object first, in the top 5, and how many got a
confident first hit of another object; the engine's defaults, through ``RetrievalEngine.query``.
Usage: python tools/probe_pasted.py [--methods dalf,sift] [--queries 12] [--seed 0] [--dir DIR]."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from dalf_retrieval.benchmark.synth import BACKGROUND_PHOTOS, OBJECT_PHOTOS, read_packaged_photo, real_objects
from dalf_retrieval.engine import IndexConfig, RetrievalEngine

SIDE = 640  # longer side of every indexed photo and host
SCALE = 0.3  # the pasted copy's size against its own photo's
TILT_DEGREES, JPEG_QUALITY = 40.0, 50
SHARED_REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def fitted(photo: np.ndarray, side: int = SIDE) -> np.ndarray:
    scale = side / max(photo.shape[:2])
    return cv2.resize(photo, (round(photo.shape[1] * scale), round(photo.shape[0] * scale)), interpolation=cv2.INTER_AREA)


def tilted(item: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """``item`` seen turned ``degrees`` about its vertical axis (its far edge shorter), and the mask of where it lies."""
    h, w = item.shape[:2]
    squeeze = np.cos(np.radians(degrees))
    shrink = 0.5 * h * (1 - 1 / (1 + np.sin(np.radians(degrees))))
    target = np.float32([[0, 0], [w * squeeze, shrink], [w * squeeze, h - shrink], [0, h]])
    warp = cv2.getPerspectiveTransform(np.float32([[0, 0], [w, 0], [w, h], [0, h]]), target)
    size = (int(np.ceil(w * squeeze)), h)
    return cv2.warpPerspective(item, warp, size), cv2.warpPerspective(np.full((h, w), 255, np.uint8), warp, size)


def pasted(host: np.ndarray, photo: np.ndarray, tilt: bool, rng: np.random.Generator) -> np.ndarray:
    """``photo`` at SCALE pasted at a random place of ``host`` (tilted and JPEG-compressed if ``tilt``)."""
    item = cv2.resize(photo, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
    mask = np.full(item.shape[:2], 255, np.uint8)
    if tilt:
        item, mask = tilted(item, TILT_DEGREES)
    canvas = host.copy()
    h, w = item.shape[:2]
    y, x = rng.integers(0, canvas.shape[0] - h + 1), rng.integers(0, canvas.shape[1] - w + 1)
    region = canvas[y:y + h, x:x + w]
    region[mask > 127] = item[mask > 127]
    if tilt:
        ok, data = cv2.imencode(".jpg", cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        canvas = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return canvas


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", default="dalf,sift")
    parser.add_argument("--queries", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dir", type=Path, default=None)
    parser.add_argument("--query-keypoints", type=int, default=None, help="keypoints extracted per query (default: the index's)")
    parser.add_argument("--precision", default=None, help="DALF precision of the index (default: the engine's)")
    args = parser.parse_args()
    work = args.dir or Path(tempfile.mkdtemp(prefix="probe-pasted-"))
    collection = work / "photos"
    objects = {Path(name).stem: fitted(read_packaged_photo(package, name)) for package, name in OBJECT_PHOTOS}
    for label, photo in objects.items():
        (collection / label).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(collection / label / "photo.png"), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    hosts = [fitted(read_packaged_photo(package, name)) for package, name in BACKGROUND_PHOTOS]
    if SHARED_REAL.is_dir():
        hosts += [fitted(views[0]) for views in real_objects(SHARED_REAL, 2, (SIDE, SIDE * 3 // 4)).values()]
    rng = np.random.default_rng(args.seed)
    chosen = rng.choice(sorted(objects), size=min(args.queries, len(objects)), replace=False)
    queries = {kind: [(label, pasted(hosts[rng.integers(len(hosts))], objects[label], kind != "pasted", rng)) for label in chosen]
               for kind in ("pasted", f"pasted, tilted {TILT_DEGREES:.0f} deg, JPEG {JPEG_QUALITY}")}
    for number, (kind, asked) in enumerate(queries.items()):  # to look at: work/queries/<kind>-<label>.png
        (work / "queries").mkdir(exist_ok=True)
        for label, pixels in asked:
            cv2.imwrite(str(work / "queries" / f"{number}-{label}.png"), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
    print(f"{len(objects)} object photos indexed, {len(hosts)} host photos (not indexed), {len(chosen)} queries of each kind, seed {args.seed}")
    print(f"{'method':<6}  {'queries':<32}  {'first':>6}  {'top 5':>6}  {'confident wrong first':>21}")
    for method in args.methods.split(","):
        directory = work / f"index-{method}"
        if not directory.exists():
            settings = {"precision": args.precision} if args.precision and method == "dalf" else {}
            with RetrievalEngine.create(directory, IndexConfig(method=method, **settings)) as engine:
                engine.index_folder(collection)
        with RetrievalEngine.open(directory) as engine:
            for kind, asked in queries.items():
                first = top5 = wrong = 0
                missed = []
                for label, pixels in asked:
                    hits = engine.query(pixels, k=5, keypoints=args.query_keypoints).hits
                    labels = [hit.label for hit in hits]
                    first += bool(labels) and labels[0] == label
                    top5 += label in labels
                    wrong += bool(hits) and labels[0] != label and bool(hits[0].confident)
                    if not labels or labels[0] != label:
                        missed.append(f"{label} -> {labels[0] if labels else 'nothing'}"
                                      + (f" ({hits[0].verified} verified{', confident' if hits[0].confident else ''})" if hits else ""))
                print(f"{method:<6}  {kind:<32}  {first:>3}/{len(asked):<2}  {top5:>3}/{len(asked):<2}  {wrong:>21}")
                if missed:
                    print(f"        missed: {'; '.join(missed)}")


if __name__ == "__main__":
    main()
