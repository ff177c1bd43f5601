"""The rows of ``index.sqlite`` as the store returns them: plain dicts, typed by their columns."""

from __future__ import annotations

from typing import TypedDict


class ImageRow(TypedDict):
    """One indexed image (table ``images``); ``words`` is left out of listings."""

    id: int  # the FAISS id; never reused
    path: str  # the key: the file's path relative to ``root``
    root: str  # the absolute folder the key is relative to
    label: str  # the folder the image is in (``scan.label_for``)
    width: int
    height: int
    n_keypoints: int
    sha256: str  # of the file's bytes: the key of its stored features
    mask_path: str | None  # relative to ``root``
    indexed_at: str  # ISO 8601, UTC
    words: bytes | None  # the histogram (``store.encode_words``), None before a vocabulary
    file_size: int | None  # with ``file_mtime_ns``: an unchanged file is not read again
    file_mtime_ns: int | None
    linked: int | None  # 1 once the image's links are made


class RemovalRow(TypedDict):
    """A file removed on purpose (table ``excluded``)."""

    root: str
    path: str
    at: str


class SkipRow(TypedDict):
    """A file that could not be indexed, and why (table ``skipped``)."""

    root: str
    path: str
    reason: str
    at: str
