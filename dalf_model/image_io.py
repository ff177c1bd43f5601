"""Reading images and masks, and turning them into what the network sees.

Every image, for indexing and for querying alike, passes through ``load_image``: files are
decoded with OpenCV with their EXIF orientation applied (the picture as a viewer shows
it), alpha dropped, 16-bit depth kept. The network input is the plain mean of the RGB
channels in [0, 1].
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Union

import cv2
import numpy as np
from PIL import Image

from .errors import ImageError, MaskError

if TYPE_CHECKING:
    import torch

ImageSource = Union[str, os.PathLike, np.ndarray]
MIN_SIDE = 32  # the 1/8 feature map must keep a few cells after the warper's unpadded conv
MAX_PIXELS = 100_000_000  # larger files are refused before decoding (a 100 MP RGB image is 300 MB)


def _decode(path: Path, flags: int) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        raise ImageError(f"{path}: cannot read file ({err.strerror or err})") from None
    decoded = cv2.imdecode(data, flags) if data.size else None
    if decoded is None:
        raise ImageError(f"{path}: not a readable image")
    return decoded


def check_pixel_count(path: Path) -> None:
    """Refuse, from the file's header and before decoding it, an image of more than
    ``MAX_PIXELS`` (a decompression bomb, or a photo that would take gigabytes). Files
    Pillow cannot read are left to the decoder to judge."""
    try:
        with warnings.catch_warnings():  # Pillow warns from 89 MP on; our own limit decides
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                width, height = image.size
    except Image.DecompressionBombError:  # Pillow's own limit, above ours
        raise ImageError(f"{path}: more than the {MAX_PIXELS:,} pixels decoded at most (a decompression bomb?)") from None
    except (OSError, ValueError, SyntaxError):
        return
    if width * height > MAX_PIXELS:
        raise ImageError(f"{path}: {width} x {height} pixels is more than the {MAX_PIXELS:,} decoded at most")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file to H x W x 3 RGB (uint8, or uint16 for 16-bit files)."""
    check_pixel_count(Path(path))
    bgr = _decode(Path(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_image(image: ImageSource) -> np.ndarray:
    """A path is decoded with ``read_image``; an array is checked and returned as is."""
    if isinstance(image, (str, os.PathLike)):
        return read_image(image)
    if not isinstance(image, np.ndarray):
        raise ImageError(f"expected an image path or a numpy array, got {type(image).__name__}")
    return image


def to_gray_tensor(image: np.ndarray) -> torch.Tensor:
    """H x W, H x W x 1, H x W x 3 (RGB) or H x W x 4 (RGBA) -> 1 x 1 x H x W float32 in [0, 1].

    uint8 is divided by 255, uint16 by 65535, floats are taken as already in [0, 1].
    """
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise ImageError(f"expected an H x W, H x W x 3 or H x W x 4 image, got shape {image.shape}")
    if image.shape[2] == 4:
        image = image[:, :, :3]
    height, width = image.shape[:2]
    if min(height, width) < MIN_SIDE:
        raise ImageError(f"image of {width} x {height} pixels is too small for DALF (at least {MIN_SIDE} per side)")
    if image.dtype == np.uint8:
        scale = 255.0
    elif image.dtype == np.uint16:
        scale = 65535.0
    elif np.issubdtype(image.dtype, np.floating):
        scale = 1.0
        if not np.isfinite(image).all():
            raise ImageError("image contains NaN or infinite values")
    else:
        raise ImageError(f"unsupported image dtype {image.dtype} (use uint8, uint16 or float in [0, 1])")
    import torch  # here: reading images needs no PyTorch

    pixels = torch.from_numpy(np.require(image, requirements=["C", "W"])).permute(2, 0, 1)[None].float()
    return (pixels / scale).mean(dim=1, keepdim=True)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Decode a mask file to H x W bool (non-zero = object)."""
    try:
        return _decode(Path(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH) > 0
    except ImageError as err:
        raise MaskError(str(err)) from None


def shrink_mask(mask: np.ndarray, margin: int) -> np.ndarray:
    """The mask eroded by ``margin`` pixels, so that keypoints keep their patch off the
    background (DALF's polar patch reaches 32 pixels out)."""
    if margin <= 0:
        return mask
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=1) > 0


def load_mask(mask: str | os.PathLike | np.ndarray, image_shape: tuple[int, int]) -> np.ndarray:
    """A mask path or array -> H x W bool, checked against the image's (H, W)."""
    name = f"{mask}: " if isinstance(mask, (str, os.PathLike)) else ""
    array = read_mask(mask) if isinstance(mask, (str, os.PathLike)) else np.asarray(mask)
    if array.ndim == 3 and array.shape[2] in (1, 3, 4):
        array = array.any(axis=2) if array.dtype == bool else array.max(axis=2)
    if array.shape != tuple(image_shape):
        raise MaskError(
            f"{name}mask is {array.shape[1] if array.ndim > 1 else '?'} x {array.shape[0]} pixels "
            f"but the image is {image_shape[1]} x {image_shape[0]}"
        )
    return array != 0


def fit_to_side(
    pixels: np.ndarray, mask: np.ndarray | None, max_side: int | None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The one resizer of both packages: ``pixels`` (any dtype, H x W or H x W x C) and the
    boolean ``mask`` downscaled so that the longer side is at most ``max_side`` (None or 0:
    no limit), and the per-axis (x, y) factors that ``to_original`` maps keypoints back with
    (None when nothing was resized)."""
    height, width = pixels.shape[:2]
    longer = max(height, width)
    if not max_side or longer <= max_side:
        return pixels, mask, None
    factor = longer / max_side
    size = (max(1, round(width / factor)), max(1, round(height / factor)))
    small = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
    if mask is not None:
        mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return small, mask, np.array([width / size[0], height / size[1]], np.float32)


def to_original(keypoints: np.ndarray, scale: np.ndarray | None) -> np.ndarray:
    """N x 2 pixel (x, y) found in an image ``fit_to_side`` resized, in the original's pixels."""
    if scale is None:
        return keypoints.astype(np.float32)
    return ((keypoints + 0.5) * scale - 0.5).astype(np.float32)
