"""What an index holds, as ``dalf-retrieve info`` and the service's ``/index`` show it."""

from __future__ import annotations

from pathlib import Path

from .config import NUMERIC_INFO
from .index.store import Store
from .index.vocabulary import Quantiser


def summary(directory: Path, store: Store, quantiser: Quantiser | None, stored: tuple[int, int]) -> dict:
    """Counts, sizes and the stored description, numbers as numbers (``NUMERIC_INFO``);
    ``stored``: (images, bytes) of the features re-ranking reads."""
    size = sum(f.stat().st_size for f in directory.rglob("*") if f.is_file())
    info = store.info()
    return {
        "directory": str(directory),
        **store.counts(),
        "removed": len(store.exclusions()),
        "skipped": len(store.skipped()),
        "vocabulary": quantiser.size if quantiser else None,
        "link_pairs": store.link_count(),
        "schema": store.schema(),
        "disk_bytes": size,
        "stored_bytes": stored[1],
        "stored_bytes_per_image": stored[1] // max(stored[0], 1),
        **{k: int(v) if k in NUMERIC_INFO else v for k, v in info.items() if k not in ("generation", "vectors_generation")},
    }
