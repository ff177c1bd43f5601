"""Finding the images of a collection: recursive, deterministic, masks beside images."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .errors import RetrievalError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
MASK_SUFFIX = ".mask.png"


@dataclass(frozen=True)
class ImageEntry:
    """One image of a collection, its key relative to the root and its optional mask."""

    path: Path  # absolute
    key: str  # relative to the root, forward slashes
    label: str  # parent folder relative to the root ("" at the root)
    mask: Path | None


def is_mask(path: Path) -> bool:
    return path.name.lower().endswith(MASK_SUFFIX)


def mask_for(image: Path) -> Path | None:
    """``<stem>.mask.png`` beside the image, if it exists."""
    candidate = image.with_name(image.stem + MASK_SUFFIX)
    return candidate if candidate.is_file() else None


def entry_for(path: Path, root: Path) -> ImageEntry:
    """The entry of one image file under ``root`` (links are not followed: a linked file
    is keyed by where the link is)."""
    path, root = Path(os.path.abspath(path)), Path(os.path.abspath(root))
    try:
        relative = path.relative_to(root)
    except ValueError:
        raise RetrievalError(f"{path}: not inside {root}") from None
    label = relative.parent.as_posix()
    return ImageEntry(path, relative.as_posix(), "" if label == "." else label, mask_for(path))


def scan_images(root: Path) -> list[ImageEntry]:
    """Every image under ``root`` (case-insensitive suffixes), masks excluded, sorted by key."""
    root = Path(os.path.abspath(root))
    files = (
        p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not is_mask(p)
    )
    return sorted((entry_for(p, root) for p in files), key=lambda e: e.key)
