"""Finding the images of a collection: recursive, deterministic, masks beside images,
labels from folders, and the glob patterns that leave files out of a scan."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path

from .errors import RetrievalError
from .index.rows import ImageRow

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
MASK_SUFFIX = ".mask.png"


@dataclass(frozen=True)
class ImageEntry:
    """One image of a collection, its key relative to the root and its optional mask."""

    path: Path  # absolute
    key: str  # relative to the root, forward slashes
    label: str  # ``label_for(key)``
    mask: Path | None


def is_mask(path: Path) -> bool:
    return path.name.lower().endswith(MASK_SUFFIX)


def mask_for(image: Path) -> Path | None:
    """``<stem>.mask.png`` beside the image, if it exists."""
    candidate = image.with_name(image.stem + MASK_SUFFIX)
    return candidate if candidate.is_file() else None


def label_for(key: str) -> str:
    """The object an image shows: its folder relative to the root; an image directly under
    the root is an object of its own, labelled by its file name (as the benchmark counts it)."""
    folder, _, name = key.rpartition("/")
    return folder or name


def shown_name(name: str) -> str:
    """``name`` as messages and records show it: a file name that is not valid UTF-8 (which
    Python holds with surrogate escapes, and SQLite cannot store) with its odd bytes as \\xNN."""
    try:
        raw = name.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:
        raw = name.encode("utf-8", "backslashreplace")
    return raw.decode("utf-8", "backslashreplace")


def valid_name(name: str) -> bool:
    """Whether ``name`` is valid UTF-8 (an index keeps only such names)."""
    return shown_name(name) == name


def row_file(row: ImageRow) -> str:
    """An indexed (or removed) row's file: its collection root joined with its key."""
    return os.path.join(row["root"], row["path"])


def matches_pattern(key: str, patterns: Sequence[str]) -> bool:
    """Whether the image keyed ``key`` is left out by one of the glob ``patterns``: a pattern
    without "/" matches any one file or folder name on the way (``*.tif``, ``thumbs``); one
    with "/" matches, from the root, the key or a folder it is in (``raw/2019-*``). Case
    sensitive, as file names are."""
    parts = key.split("/")
    for pattern in patterns:
        anchored = pattern.strip("/")
        if "/" in anchored:
            candidates = ("/".join(parts[: n + 1]) for n in range(len(parts)))
        else:
            candidates = iter(parts)
        if any(fnmatchcase(candidate, anchored) for candidate in candidates):
            return True
    return False


def check_patterns(patterns: Sequence[str]) -> None:
    """Refuse a pattern that names nothing (empty, or only slashes)."""
    for pattern in patterns:
        if not pattern.strip("/"):
            raise RetrievalError(f"exclusion pattern {pattern!r} matches no name; give a glob such as '*.tif' or 'thumbs'")


def entry_for(path: Path, root: Path) -> ImageEntry:
    """The entry of one image file under ``root`` (links are not followed: a linked file
    is keyed by where the link is)."""
    path, root = Path(os.path.abspath(path)), Path(os.path.abspath(root))
    try:
        relative = path.relative_to(root)
    except ValueError:
        raise RetrievalError(f"{path}: not inside {root}") from None
    key = relative.as_posix()
    return ImageEntry(path, key, label_for(key), mask_for(path))


def scan_images(root: Path) -> list[ImageEntry]:
    """Every image under ``root`` (case-insensitive suffixes), masks excluded, sorted by key."""
    root = Path(os.path.abspath(root))
    files = (
        p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not is_mask(p)
    )
    return sorted((entry_for(p, root) for p in files), key=lambda e: e.key)
