"""Which images a query may return: by label, by the folder of their key, by when they were
indexed. A filter becomes the sorted ids of the images it keeps (``Store.ids_matching``, on
the database's indexes), which the first stage searches among (``VectorIndex.search``) and
every later stage admits (``admitted``), so no stage can bring in an image left out."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np


@dataclass(frozen=True)
class ImageFilter:
    """The images a query may return; an empty filter keeps every image."""

    labels: tuple[str, ...] = ()  # any of these labels (none: every label)
    under: str = ""  # key under this folder of the collection, as ``list`` shows keys (``bags/2024``)
    since: str = ""  # indexed at or after this time: ISO 8601, UTC (``normalised_since``)

    def __bool__(self) -> bool:
        return bool(self.labels or self.under or self.since)


def normalised_under(folder: str) -> str:
    """A folder of keys without leading ``./`` or slashes at either end ('' for every key)."""
    folder = folder.replace("\\", "/").strip("/")
    while folder.startswith("./"):
        folder = folder[2:].lstrip("/")
    return "" if folder == "." else folder


def normalised_since(moment: str) -> str:
    """``moment`` (ISO 8601: a date, or a date and time; UTC unless it names a zone) in the
    form the index records times in, so that the two compare as text; ValueError if it is none."""
    if not moment:
        return ""
    try:
        parsed = datetime.fromisoformat(moment.strip())
    except ValueError:
        raise ValueError(f"since must be a date or time in ISO 8601 (2026-12-21, 2026-12-21T09:30, ...), got {moment!r}") from None
    if parsed.tzinfo is None:
        parsed = parsed.replace(tzinfo=timezone.utc)
    return parsed.astimezone(timezone.utc).isoformat(timespec="seconds")


def key_range(folder: str) -> tuple[str, str]:
    """The keys under ``folder``, as a half-open range of text (``folder/`` <= key < ``folder0``:
    '0' follows '/'), which the database's index on keys answers without a scan."""
    return folder + "/", folder + "0"


def admitted(allowed: np.ndarray | None, ids: Sequence[int]) -> list[bool]:
    """Whether each of ``ids`` is among the sorted ``allowed`` (None: every id is)."""
    if allowed is None:
        return [True] * len(ids)
    if not len(allowed):
        return [False] * len(ids)
    wanted = np.asarray(ids, np.int64)
    at = np.minimum(np.searchsorted(allowed, wanted), len(allowed) - 1)
    return (allowed[at] == wanted).tolist()
