"""The ``hard`` preset of ``make-dataset``: views that look like users' photos.

Each view shows its printed sheet small in a cluttered scene: a crop of a real photograph with
other printed items lying on it, the sheet covering 5-25% of the frame (so up to 2.2x linear
scale change between views), tilted in 3-D under a pinhole camera (mostly mildly, up to 60
degrees), bent (thin-plate spline and creases), in some views with a part folded over to
show its back face, partly hidden by another item, shot with motion blur or in dim light
with sensor noise (the rates are the constants below). The mask is the sheet's visible part
(both faces). The scene photographs are never object sources, so no object's print appears
in another's background.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .warps import fold_height, tps_field

# photographs of scenes (indoor, street, people) used only as backgrounds and clutter
SCENE_PHOTOS = (
    ("skimage", "astronaut.png"), ("skimage", "coffee.png"), ("skimage", "chelsea.png"),
    ("skimage", "rocket.jpg"), ("skimage", "motorcycle_left.png"), ("skimage", "camera.png"),
)
TILE_MIN_SIDE, TILES_PER_SIDE = 128, 5  # smaller tiles than the default preset's: the sheets are small
VIEWS_FILE = "views.json"  # what each view drew (``HardView``), for results by view property
COVERAGE = (0.05, 0.25)  # fraction of the frame the sheet covers, drawn log-uniformly
MAX_TILT_DEGREES, TILT_SPREAD_DEGREES = 60.0, 25.0  # |N(0, 25)| degrees, at most 60: 7% of views beyond 45
FOLD_RATE, OCCLUSION_RATE, MOTION_BLUR_RATE, DIM_RATE = 0.15, 0.25, 0.2, 0.2  # how often a view has each
PAPER = np.array([232.0, 228.0, 218.0])  # the back face of a print


@dataclass(frozen=True)
class HardView:
    """What one view drew, for analysing results by view property."""

    coverage: float  # fraction of the frame inside the mask
    tilt_degrees: float
    folded: bool  # a flap shows the back face
    occluded: float  # fraction of the sheet hidden by another item
    motion_blur: float  # kernel length in pixels (0: none)
    dim: bool


def _rotation(tilt: float, axis_angle: float, spin: float) -> np.ndarray:
    """3-D rotation: ``spin`` in the sheet's plane, then ``tilt`` about an in-plane axis."""
    c, s = np.cos(spin), np.sin(spin)
    in_plane = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    axis = np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    about_axis = np.eye(3) + np.sin(tilt) * cross + (1 - np.cos(tilt)) * cross @ cross
    return about_axis @ in_plane


def _sheet_homography(rotation: np.ndarray, scale: float, centre: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Homography from centred sheet pixels (u, v, 1) to canvas pixels, pinhole camera with a
    focal length of the canvas width, the sheet's centre at depth f."""
    width, height = size
    focal = float(width)
    camera = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    placement = np.column_stack([scale * rotation[:, 0], scale * rotation[:, 1], [centre[0], centre[1], focal]])
    return camera @ placement


def _projected_area(homography: np.ndarray, tw: int, th: int) -> float:
    corners = np.array([[-tw / 2, -th / 2, 1], [tw / 2, -th / 2, 1], [tw / 2, th / 2, 1], [-tw / 2, th / 2, 1]]).T
    projected = homography @ corners
    xy = (projected[:2] / projected[2]).T.astype(np.float32)
    return float(abs(cv2.contourArea(xy)))


def scene_background(photo: np.ndarray, rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A random crop (half to all of the photo's shorter side), maybe mirrored, resized to ``size``."""
    width, height = size
    ph, pw = photo.shape[:2]
    aspect = width / height
    crop_h = int(min(ph, pw / aspect) * rng.uniform(0.5, 1.0))
    crop_w = int(crop_h * aspect)
    y, x = rng.integers(0, ph - crop_h + 1), rng.integers(0, pw - crop_w + 1)
    crop = photo[y : y + crop_h, x : x + crop_w]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)


def _paste_item(canvas: np.ndarray, item: np.ndarray, rng: np.random.Generator, area: float, centre: np.ndarray) -> np.ndarray:
    """Lay ``item`` (RGB) on ``canvas`` in place: ``area`` pixels, rotated, a little skewed,
    centred at ``centre``; returns its coverage (float H x W)."""
    height, width = canvas.shape[:2]
    ih, iw = item.shape[:2]
    factor = np.sqrt(area / (ih * iw))
    corners = np.array([[0, 0], [iw, 0], [iw, ih], [0, ih]], np.float32)
    angle = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    placed = (corners - [iw / 2, ih / 2]) * factor
    placed = placed * rng.uniform(0.85, 1.15, size=(4, 2))  # mild perspective
    placed = placed @ rot.T + centre
    warp = cv2.getPerspectiveTransform(corners, placed.astype(np.float32))
    pixels = cv2.warpPerspective(item.astype(np.float32), warp, (width, height), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpPerspective(np.ones((ih, iw), np.float32), warp, (width, height), flags=cv2.INTER_LINEAR)
    shade = rng.uniform(0.7, 1.1)
    canvas *= 1 - alpha[..., None]
    canvas += alpha[..., None] * pixels * shade
    return alpha


def _smooth_field(controls: np.ndarray, offsets: np.ndarray, u: np.ndarray, v: np.ndarray, step: int = 4) -> np.ndarray:
    """The thin-plate spline through (``controls``, ``offsets``) at the sheet points (u, v),
    evaluated every ``step`` pixels and interpolated between (the field is smooth; this is
    most of a view's rendering time otherwise)."""
    height, width = u.shape
    coarse = np.column_stack([u[::step, ::step].ravel(), v[::step, ::step].ravel()])
    field = tps_field(controls, offsets, coarse).reshape(*u[::step, ::step].shape, 2).astype(np.float32)
    rows, cols = np.arange(height) / step, np.arange(width) / step
    map_x, map_y = np.meshgrid(cols.astype(np.float32), rows.astype(np.float32))
    return cv2.remap(field, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


def _motion_blur(image: np.ndarray, length: float, angle: float) -> np.ndarray:
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    half = (size - 1) / 2
    for t in np.linspace(-0.5, 0.5, 4 * size):
        x, y = half + t * length * np.cos(angle), half + t * length * np.sin(angle)
        kernel[int(round(np.clip(y, 0, size - 1))), int(round(np.clip(x, 0, size - 1)))] = 1
    return cv2.filter2D(image, -1, kernel / kernel.sum())


def render_hard_view(
    texture: np.ndarray, scene: np.ndarray, clutter: list[np.ndarray], rng: np.random.Generator, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, HardView]:
    """One view of ``texture`` as a bent, tilted, maybe folded sheet in a cluttered scene:
    (RGB uint8, mask, what was drawn)."""
    width, height = size
    th, tw = texture.shape[:2]
    canvas = scene_background(scene, rng, size)
    for _ in range(rng.integers(3, 8)):  # items lying around, behind the sheet
        item = clutter[rng.integers(len(clutter))]
        area = rng.uniform(0.03, 0.15) * width * height
        _paste_item(canvas, item, rng, area, rng.uniform(0, 1, 2) * (width, height))

    # the sheet: pose under a pinhole camera, scaled to cover the drawn fraction of the frame
    coverage = float(np.exp(rng.uniform(*np.log(COVERAGE))))
    tilt = np.radians(min(MAX_TILT_DEGREES, abs(rng.normal(0, TILT_SPREAD_DEGREES))))  # mostly mild, now and then 45-60
    rotation = _rotation(tilt, rng.uniform(0, np.pi), rng.uniform(-np.pi, np.pi))
    scale = 1.0
    for _ in range(2):
        centre_offset = np.zeros(2)
        area = _projected_area(_sheet_homography(rotation, scale, centre_offset, size), tw, th)
        scale *= np.sqrt(coverage * width * height / area)
    side = np.sqrt(coverage * width * height)
    centre = (rng.uniform(0, 1, 2) - 0.5) * np.maximum([width - side, height - side], 0) * 0.9
    to_canvas = _sheet_homography(rotation, scale, centre, size)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    sheet_h = np.linalg.inv(to_canvas) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    in_front = sheet_h[2] > 0
    u = (sheet_h[0] / np.where(in_front, sheet_h[2], 1)).reshape(height, width)
    v = (sheet_h[1] / np.where(in_front, sheet_h[2], 1)).reshape(height, width)
    # bending: a thin-plate-spline warp and creases with their parallax, in sheet pixels
    bend = rng.uniform(0.3, 1.0)
    grid = np.linspace(-0.5, 0.5, 4)
    controls = np.array([(gx * tw, gy * th) for gy in grid for gx in grid])
    offsets = rng.normal(0, 0.06 * bend * max(tw, th), size=controls.shape)
    warp = _smooth_field(controls, offsets, u, v)
    u, v = u + warp[..., 0], v + warp[..., 1]
    creases = fold_height(u, v, rng, bend, max(tw, th))
    gv, gu = np.gradient(creases)
    u, v = u + 0.15 * creases, v + 0.15 * creases
    inside = lambda a, b: (np.abs(a) <= tw / 2) & (np.abs(b) <= th / 2) & in_front.reshape(height, width)  # noqa: E731
    front = inside(u, v)
    # a corner folded over: what lies beyond a line is mirrored onto the near side, back face up
    back = np.zeros_like(front)
    bu, bv = u, v
    folded = rng.random() < FOLD_RATE
    if folded:
        angle = rng.uniform(-np.pi, np.pi)
        normal = np.array([np.cos(angle), np.sin(angle)])
        reach = 0.5 * abs(normal[0]) * tw + 0.5 * abs(normal[1]) * th
        offset = rng.uniform(0.35, 0.7) * reach  # the line cuts off a flap of the sheet
        distance = normal[0] * u + normal[1] * v - offset
        bu, bv = u - 2 * distance * normal[0], v - 2 * distance * normal[1]
        back = (distance <= 0) & inside(bu, bv)
        front = front & (distance <= 0) & ~back
    map_x, map_y = (u + tw / 2).astype(np.float32), (v + th / 2).astype(np.float32)
    sheet = cv2.remap(texture.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if folded:
        through = cv2.remap(texture.astype(np.float32), (bu + tw / 2).astype(np.float32), (bv + th / 2).astype(np.float32),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        paper = 0.85 * PAPER + 0.15 * through.mean(-1, keepdims=True)  # the print shows faintly through
        sheet = np.where(back[..., None], paper, sheet)
    coverage_mask = (front | back).astype(np.float32)
    alpha = cv2.GaussianBlur(coverage_mask, (3, 3), 0.7)  # anti-aliased edge
    light = np.array([*rng.normal(0, 0.5, 2), 1.0])
    light /= np.linalg.norm(light)
    shade = np.clip((-gu * light[0] - gv * light[1] + light[2]) / np.sqrt(1 + gu**2 + gv**2) / light[2], 0.35, 1.4)
    shade = np.where(back, 0.8 * shade, shade)  # the flap's underside faces away from the light
    gain = rng.uniform(0.8, 1.15) * rng.uniform(0.92, 1.08, size=3)
    sheet = np.clip(sheet * shade[..., None] * gain, 0, 255)
    canvas = alpha[..., None] * sheet + (1 - alpha[..., None]) * canvas
    visible = coverage_mask > 0.5

    # another item partly on top of the sheet
    occluded = 0.0
    if rng.random() < OCCLUSION_RATE and visible.any():
        rows, cols = np.nonzero(visible)
        pick = rng.integers(len(rows))
        area = rng.uniform(0.15, 0.4) * visible.sum()
        cover = _paste_item(canvas, clutter[rng.integers(len(clutter))], rng, area, np.array([cols[pick], rows[pick]], float))
        hidden = visible & (cover > 0.5)
        occluded = float(hidden.sum() / max(visible.sum(), 1))
        visible &= ~hidden

    # the camera: motion blur, or dim light with sensor noise, or neither
    blur = 0.0
    dim = False
    roll = rng.random()
    if roll < MOTION_BLUR_RATE:
        blur = float(rng.uniform(3, 8))
        canvas = _motion_blur(canvas, blur, rng.uniform(0, np.pi))
    elif roll < MOTION_BLUR_RATE + DIM_RATE:
        dim = True
        canvas = 255.0 * (canvas * rng.uniform(0.2, 0.45) / 255.0) ** rng.uniform(0.9, 1.2)
        canvas += rng.normal(0, rng.uniform(3, 7), canvas.shape)
    else:
        canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(0.3, 1.0))
    canvas += rng.normal(0, 2, canvas.shape)
    image = np.clip(canvas, 0, 255).round().astype(np.uint8)
    drawn = HardView(float(visible.mean()), float(np.degrees(tilt)), bool(folded and back.any()), occluded, blur, dim)
    return image, visible, drawn
