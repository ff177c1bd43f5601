"""A deformable-object dataset generator (``dalf-retrieve make-dataset``).

Objects are tiles of real photographs that ship inside installed packages (scikit-image's
and scikit-learn's sample images). Each view renders its tile as a deformable sheet: a
smooth random thin-plate-spline warp and folds (mild in the first view, strong in the
last), in-plane rotation over the whole circle, scale change and perspective tilt,
shading along the folds, illumination change, over another photo as background, then blur
and noise. Masks are exact (the sheet's own coverage). Deterministic for a seed: every view
draws from a generator seeded by (seed, object, view).
"""

from __future__ import annotations

import importlib.resources
import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import RetrievalError
from .warps import fold_height, tps_field

logger = logging.getLogger(__name__)

# (package, file) of the photographs used as objects; textures serve as backgrounds.
OBJECT_PHOTOS = (
    ("skimage", "astronaut.png"), ("skimage", "coffee.png"), ("skimage", "chelsea.png"),
    ("skimage", "rocket.jpg"), ("skimage", "motorcycle_left.png"), ("skimage", "hubble_deep_field.jpg"),
    ("skimage", "ihc.png"), ("skimage", "retina.jpg"), ("skimage", "camera.png"),
    ("skimage", "coins.png"), ("skimage", "cell.png"), ("skimage", "clock_motion.png"),
    ("sklearn", "china.jpg"), ("sklearn", "flower.jpg"),
)
BACKGROUND_PHOTOS = (
    ("skimage", "brick.png"), ("skimage", "grass.png"), ("skimage", "gravel.png"),
    ("skimage", "page.png"), ("skimage", "text.png"), ("skimage", "color.png"), ("skimage", "moon.png"),
)
TILE_MIN_SIDE = 160
MIN_TEXTURE = 1.5  # mean |Laplacian| of a tile; flatter tiles (sky, blank walls) are left out
REAL_BAG_VIDEO, REAL_KANAGAWA = "deform_bag.mp4", ("kanagawa_1.png", "kanagawa_2.png")


@dataclass(frozen=True)
class DatasetSpec:
    objects: int = 40
    views: int = 8
    distractors: int = 20
    size: tuple[int, int] = (400, 300)  # width, height
    seed: int = 0
    preset: str = "default"  # "default" or "hard" (``hard``: small sheets in cluttered real scenes)


PRESETS = ("default", "hard")
HARD_SIZE = (640, 480)  # the hard preset's default frame: small objects need the pixels


def read_packaged_photo(package: str, name: str) -> np.ndarray:
    """An RGB uint8 photo bundled with scikit-image or scikit-learn."""
    if package == "sklearn":
        from sklearn.datasets import load_sample_image

        return load_sample_image(name)
    from PIL import Image  # quiet about the ICC profiles of some of these files, unlike libpng

    with Image.open(importlib.resources.files(package) / "data" / name) as image:
        return np.asarray(image.convert("RGB"))


def photo_tiles(photo: np.ndarray, min_side: int = TILE_MIN_SIDE, most: int = 4) -> list[np.ndarray]:
    """Non-overlapping tiles of at least ``min_side`` pixels, at most ``most`` x ``most`` per photo."""
    height, width = photo.shape[:2]
    rows = max(1, min(most, height // min_side))
    cols = max(1, min(most, width // min_side))
    th, tw = height // rows, width // cols
    return [photo[r * th : (r + 1) * th, c * tw : (c + 1) * tw] for r in range(rows) for c in range(cols)]


def texture_score(tile: np.ndarray) -> float:
    """Mean absolute Laplacian of the lightly smoothed gray tile: how much detail it has."""
    gray = cv2.GaussianBlur(cv2.cvtColor(tile, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1)
    return float(np.abs(cv2.Laplacian(gray, cv2.CV_32F)).mean())


def object_textures(
    count: int, seed: int, photos: tuple[tuple[str, str], ...] = OBJECT_PHOTOS, min_side: int = TILE_MIN_SIDE, most: int = 4,
) -> list[tuple[str, np.ndarray]]:
    """``count`` distinct textured tiles (name, RGB), spread over as many ``photos`` as possible.

    Tiles of one photo share its texture statistics (16 star-field tiles of the Hubble deep
    field look alike), so objects are dealt round-robin over the photos in a seeded order;
    remaining tiles come after, for distractors.
    """
    rng = np.random.default_rng(seed)
    per_photo = []
    for package, name in photos:
        tiles = [
            (f"{Path(name).stem}_{i}", tile)
            for i, tile in enumerate(photo_tiles(read_packaged_photo(package, name), min_side, most))
            if texture_score(tile) >= MIN_TEXTURE
        ]
        per_photo.append([tiles[i] for i in rng.permutation(len(tiles))])
    per_photo = [per_photo[i] for i in rng.permutation(len(per_photo)) if per_photo[i]]
    dealt = [tiles[r] for r in range(max(map(len, per_photo))) for tiles in per_photo if r < len(tiles)]
    if count > len(dealt):
        raise ValueError(f"at most {len(dealt)} distinct objects and distractors can be made, asked for {count}")
    return dealt[:count]


def render_view(texture: np.ndarray, background: np.ndarray, difficulty: float, rng: np.random.Generator, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """One view of ``texture`` as a deformed sheet over ``background``: (RGB, mask)."""
    width, height = size
    th, tw = texture.shape[:2]
    fit = 0.8 * min(width / tw, height / th)
    scale = fit * rng.uniform(0.7, 1.05)
    angle = rng.uniform(-np.pi, np.pi) if difficulty > 0 else rng.uniform(-0.1, 0.1)
    tilt = rng.normal(0, 0.6e-3 * difficulty, size=2) / max(tw, th) * 400
    shift = rng.uniform(-0.08, 0.08, size=2) * (width, height)
    # canvas -> centred sheet coordinates: inverse similarity, then inverse perspective
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    cx, cy = xs - width / 2 - shift[0], ys - height / 2 - shift[1]
    cos, sin = np.cos(angle), np.sin(angle)
    u = (cos * cx + sin * cy) / scale
    v = (-sin * cx + cos * cy) / scale
    w = 1.0 + tilt[0] * u + tilt[1] * v
    u, v = u / w, v / w
    # smooth non-rigid warp and fold parallax, both in sheet pixels
    side = max(tw, th)
    grid = np.linspace(-0.5, 0.5, 4)
    controls = np.array([(gx * tw, gy * th) for gy in grid for gx in grid])
    offsets = rng.normal(0, 0.07 * difficulty * side, size=controls.shape)
    points = np.column_stack([u.ravel(), v.ravel()])
    warp = tps_field(controls, offsets, points).reshape(height, width, 2)
    u, v = u + warp[..., 0], v + warp[..., 1]
    folds = fold_height(u, v, rng, difficulty, side)
    gv, gu = np.gradient(folds)
    u, v = u + 0.15 * folds, v + 0.15 * folds  # parallax of the raised folds
    map_x = (u + tw / 2).astype(np.float32)
    map_y = (v + th / 2).astype(np.float32)
    sheet = cv2.remap(texture.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    alpha = cv2.remap(np.ones((th, tw), np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    # shading along the folds (Lambertian, light from a random direction) and illumination
    light = np.array([*rng.normal(0, 0.5, 2), 1.0])
    light /= np.linalg.norm(light)
    normal_z = 1.0 / np.sqrt(1 + gu**2 + gv**2)
    shade = np.clip((-gu * light[0] - gv * light[1] + light[2]) * normal_z / light[2], 0.35, 1.4)
    gain = rng.uniform(1 - 0.35 * difficulty, 1 + 0.25 * difficulty) * rng.uniform(0.92, 1.08, size=3)
    sheet = sheet * (shade[..., None] * gain) + rng.uniform(-20, 20) * difficulty
    gamma = rng.uniform(1 - 0.3 * difficulty, 1 + 0.3 * difficulty)
    sheet = 255.0 * (np.clip(sheet, 0, 255) / 255.0) ** gamma
    back = cv2.resize(background, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    image = alpha[..., None] * sheet + (1 - alpha[..., None]) * back
    blur = rng.uniform(0, 1.5 * difficulty)
    if blur > 0.3:
        image = cv2.GaussianBlur(image, (0, 0), blur)
    image += rng.normal(0, 1 + 5 * difficulty, image.shape)
    return np.clip(image, 0, 255).round().astype(np.uint8), alpha >= 0.5


def background_images(size: tuple[int, int]) -> list[np.ndarray]:
    return [read_packaged_photo(p, n) for p, n in BACKGROUND_PHOTOS]


def real_folder(given: Path | None, fallback: Path | None = None, use: bool = True) -> Path | None:
    """The folder of real sequences to add: ``given`` (which must be a folder), else the
    caller's ``fallback`` where it is a folder; None when not ``use``d or none is there."""
    if not use:
        return None
    if given is not None:
        if not given.is_dir():
            raise RetrievalError(f"{given}: not a directory")
        return given
    return fallback if fallback is not None and fallback.is_dir() else None


def real_objects(folder: Path, views: int, size: tuple[int, int]) -> dict[str, list[np.ndarray]]:
    """Frames of ``deform_bag.mp4`` and the kanagawa pair, where present, resized."""
    found: dict[str, list[np.ndarray]] = {}
    video = folder / REAL_BAG_VIDEO
    if video.is_file():
        capture = cv2.VideoCapture(str(video))
        total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        frames = []
        for index in np.linspace(0, max(total - 1, 0), views).round().astype(int):
            capture.set(cv2.CAP_PROP_POS_FRAMES, int(index))
            ok, frame = capture.read()
            if ok:
                frames.append(cv2.resize(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), size, interpolation=cv2.INTER_AREA))
        capture.release()
        if len(frames) >= 2:
            found["real_bag"] = frames
    pair = [folder / name for name in REAL_KANAGAWA]
    if all(p.is_file() for p in pair):
        found["real_kanagawa"] = [
            cv2.resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), size, interpolation=cv2.INTER_AREA) for p in pair
        ]
    return found


def write_png(path: Path, rgb_or_mask: np.ndarray) -> None:
    image = rgb_or_mask.astype(np.uint8) * 255 if rgb_or_mask.dtype == bool else cv2.cvtColor(rgb_or_mask, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: cannot write")


def make_dataset(
    out: Path,
    spec: DatasetSpec = DatasetSpec(),
    real_folder: Path | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> dict[str, int]:
    """Write the dataset under ``out``; returns counts (objects, distractors, images, real).
    The ``hard`` preset also writes ``views.json``: what each rendered view drew."""
    from . import hard

    if spec.views < 2:
        raise ValueError("every object needs at least 2 views")
    if spec.preset not in PRESETS:
        raise ValueError(f"unknown preset {spec.preset!r}; choose one of {', '.join(PRESETS)}")
    is_hard = spec.preset == "hard"
    if is_hard:
        scene_names = set(hard.SCENE_PHOTOS)
        sources = tuple(p for p in OBJECT_PHOTOS if p not in scene_names)
        textures = object_textures(spec.objects + spec.distractors, spec.seed, sources, hard.TILE_MIN_SIDE, hard.TILES_PER_SIDE)
        scenes = [read_packaged_photo(*p) for p in hard.SCENE_PHOTOS]
        clutter = [tile for photo in scenes for tile in photo_tiles(photo, hard.TILE_MIN_SIDE, hard.TILES_PER_SIDE)]
    else:
        textures = object_textures(spec.objects + spec.distractors, spec.seed)
        backgrounds = background_images(spec.size)
    real = real_objects(real_folder, spec.views, spec.size) if real_folder is not None else {}
    jobs = [(name, tex, spec.views) for name, tex in textures[: spec.objects]]
    jobs += [(f"distractor_{name}", tex, 1) for name, tex in textures[spec.objects :]]
    total = sum(v for _, _, v in jobs) + sum(len(f) for f in real.values())
    done, drawn = 0, {}
    for obj, (name, texture, views) in enumerate(jobs):
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        for view in range(views):
            rng = np.random.default_rng([spec.seed, obj, view])
            if is_hard:
                image, mask, what = hard.render_hard_view(texture, scenes[rng.integers(len(scenes))], clutter, rng, spec.size)
                drawn[f"{name}/view{view:02d}.png"] = asdict(what)
            else:
                difficulty = view / (views - 1) if views > 1 else rng.uniform(0.2, 1.0)
                background = backgrounds[rng.integers(len(backgrounds))]
                image, mask = render_view(texture, background, difficulty, rng, spec.size)
            write_png(folder / f"view{view:02d}.png", image)
            write_png(folder / f"view{view:02d}.mask.png", mask)
            done += 1
            if progress:
                progress(done, total, f"{name}/view{view:02d}.png")
    for name, frames in real.items():
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        for view, frame in enumerate(frames):
            write_png(folder / f"view{view:02d}.png", frame)
            done += 1
            if progress:
                progress(done, total, f"{name}/view{view:02d}.png")
    if drawn:
        (out / hard.VIEWS_FILE).write_text(json.dumps(drawn, indent=1))
    return {"objects": spec.objects + len(real), "distractors": spec.distractors, "images": total, "real_objects": len(real)}
