"""Small JPEG renditions of indexed images, made on first request and kept in a folder of
bounded size (least recently used first out).

The cache lives outside the index directory (by default in the user cache), so that an
index on read-only storage still gets thumbnails and ``dalf-retrieve check`` never sees
them. A thumbnail is keyed by the file's absolute path, size, modification time and the
rendition's size: a changed file gets a new one, and the old one ages out.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from dalf_model.image_io import read_image

SIZES = (128, 256, 512, 1024)  # longer side of the renditions served; others are refused
QUALITY = 85


def render(path: Path, size: int) -> bytes:
    """The image at ``path`` as a JPEG whose longer side is at most ``size``."""
    pixels = read_image(path)
    if pixels.dtype != np.uint8:
        pixels = cv2.normalize(pixels.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    height, width = pixels.shape[:2]
    factor = max(height, width) / size
    if factor > 1:
        pixels = cv2.resize(pixels, (max(1, round(width / factor)), max(1, round(height / factor))), interpolation=cv2.INTER_AREA)
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
    if not ok:
        raise OSError(f"{path}: could not encode a thumbnail")
    return encoded.tobytes()


def _store(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` through a temporary file, so that no reader sees half
    of it (no fsync: a thumbnail lost in a power cut is made again)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(dir=target.parent, prefix=".", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as out:
            out.write(data)
        os.replace(name, target)
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise


class ThumbnailCache:
    """Thumbnails under ``folder``, at most ``budget`` bytes in all; safe across threads."""

    def __init__(self, folder: Path, budget: int) -> None:
        self.folder, self.budget = folder, budget
        self._lock = threading.Lock()
        self._files: OrderedDict[Path, int] = OrderedDict()  # path -> bytes, least recently used first
        self._total = 0
        self._scanned = False

    def _scan(self) -> None:
        """Learn what an earlier run left, oldest first (the lock is held)."""
        found = []
        if self.folder.is_dir():
            for entry in self.folder.glob("*/*.jpg"):
                try:
                    stat = entry.stat()
                except OSError:
                    continue
                found.append((stat.st_mtime_ns, entry, stat.st_size))
        for _, entry, size in sorted(found):
            self._files[entry] = size
            self._total += size
        self._scanned = True

    def key(self, source: Path, size: int) -> Path:
        """Where the thumbnail of ``source`` at ``size`` is kept (OSError if it is gone)."""
        stat = source.stat()
        digest = hashlib.sha256(f"{source}\0{stat.st_size}\0{stat.st_mtime_ns}\0{size}".encode()).hexdigest()
        return self.folder / digest[:2] / f"{digest}.jpg"

    def get(self, source: Path, size: int) -> bytes:
        """The JPEG thumbnail of ``source``, rendered and stored when not cached yet."""
        target = self.key(source, size)
        with self._lock:
            if not self._scanned:
                self._scan()
            known = target in self._files
            if known:
                self._files.move_to_end(target)
        if known:
            try:
                data = target.read_bytes()
                os.utime(target)  # the order survives a restart
                return data
            except OSError:
                self._forget(target)
        data = render(source, size)
        _store(target, data)
        with self._lock:
            if target not in self._files:
                self._files[target] = len(data)
                self._total += len(data)
            self._evict()
        return data

    def _forget(self, target: Path) -> None:
        with self._lock:
            self._total -= self._files.pop(target, 0)

    def _evict(self) -> None:
        """Delete the least recently used thumbnails while over budget (the lock is held)."""
        while self._total > self.budget and len(self._files) > 1:
            oldest, size = self._files.popitem(last=False)
            self._total -= size
            oldest.unlink(missing_ok=True)

    @property
    def total_bytes(self) -> int:
        return self._total
