"""Reading a retrieval benchmark dataset laid out by the convention in docs/benchmark.md:
one folder per object, masks as ``<view>.mask.png``, optional ``queries.txt``."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image

from ..errors import RetrievalError
from ..scan import ImageEntry, scan_images

QUERIES_FILE = "queries.txt"
EXIF_ORIENTATION, TRANSPOSING_ORIENTATIONS = 0x0112, {5, 6, 7, 8}


class DatasetError(RetrievalError):
    """The dataset's layout is not usable."""


@dataclass
class Dataset:
    root: Path
    entries: dict[str, ImageEntry]  # every image, by key
    queries: list[str]
    database: list[str]  # every image that is not a query
    labels: dict[str, str] = field(default_factory=dict)  # key -> object

    def relevant(self, query: str) -> list[str]:
        """The other views of the query's object in the database."""
        return [k for k in self.database if self.labels[k] == self.labels[query] and k != query]

    @property
    def objects(self) -> list[str]:
        counts = defaultdict(int)
        for key in self.entries:
            counts[self.labels[key]] += 1
        return sorted(label for label, n in counts.items() if n >= 2)

    def counts(self) -> dict[str, int]:
        return {
            "images": len(self.entries),
            "objects": len(self.objects),
            "distractors": len(self.entries) - sum(1 for k in self.entries if self.labels[k] in set(self.objects)),
            "queries": len(self.queries),
            "database": len(self.database),
            "masks": sum(1 for e in self.entries.values() if e.mask is not None),
        }


def displayed_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image as displayed (EXIF orientation applied), from its header."""
    with Image.open(path) as image:
        width, height = image.size
        orientation = image.getexif().get(EXIF_ORIENTATION, 1)
    return (height, width) if orientation in TRANSPOSING_ORIENTATIONS else (width, height)


def load_dataset(root: str | Path, check_masks: bool = True) -> Dataset:
    """Parse and validate a dataset; raises DatasetError with the offending file named."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    entries = {e.key: e for e in scan_images(root)}
    # an image directly under the root is its own object, a distractor (``scan.label_for``)
    labels = {key: e.label for key, e in entries.items()}
    by_object = defaultdict(list)
    for key in entries:
        by_object[labels[key]].append(key)
    if not any(len(keys) >= 2 for keys in by_object.values()):
        raise DatasetError(f"{root}: no object folder with at least two views")
    listed = root / QUERIES_FILE
    if listed.is_file():
        queries = [line.strip() for line in listed.read_text().splitlines() if line.strip() and not line.startswith("#")]
        for query in queries:
            if query not in entries:
                raise DatasetError(f"{listed}: query {query!r} is not an image of the dataset")
            if len(by_object[labels[query]]) < 2:
                raise DatasetError(f"{listed}: query {query!r} has no other view of its object")
    else:
        queries = [sorted(keys)[0] for _, keys in sorted(by_object.items()) if len(keys) >= 2]
    if check_masks:
        for entry in entries.values():
            if entry.mask is not None:
                image_size, mask_size = displayed_size(entry.path), displayed_size(entry.mask)
                if image_size != mask_size:
                    raise DatasetError(
                        f"{entry.mask}: mask is {mask_size[0]} x {mask_size[1]} but its image is "
                        f"{image_size[0]} x {image_size[1]}"
                    )
    if not queries:
        raise DatasetError(f"{listed}: lists no queries")
    query_set = set(queries)
    for query in queries:
        if all(k in query_set for k in by_object[labels[query]]):
            raise DatasetError(f"{listed}: every view of {labels[query]!r} is a query; leave one in the database")
    database = [k for k in sorted(entries) if k not in query_set]
    return Dataset(root.resolve(), entries, queries, database, labels)
