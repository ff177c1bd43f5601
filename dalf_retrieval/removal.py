"""Which indexed images a name given by a user means (a file path, a key, the bytes of a
file), removing images on purpose, and bringing them back (``restore``)."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

from dalf_model.weights import file_sha256

from .errors import RetrievalError
from .index.rows import ImageRow, RemovalRow
from .index.store import Store
from .ingest import Ingest
from .results import AddReport, Progress
from .scan import entry_for, shown_name, valid_name

Row = TypeVar("Row", ImageRow, RemovalRow)


def named(name: str | os.PathLike, at: Callable[[str, str], list[Row]], keyed: Callable[[str], list[Row]]) -> list[Row]:
    """The rows ``name`` names: as a file, those ``at`` (root, key) for each folder above it
    as the root (links not followed, as keys are made); else those ``keyed`` by it."""
    absolute = Path(os.path.abspath(name))
    if not valid_name(str(absolute)):
        return []  # never indexed: the index keeps only valid UTF-8 names
    found = [r for root in absolute.parents for r in at(str(root), absolute.relative_to(root).as_posix())]
    return found or keyed(str(name))


def images_named(store: Store, name: str | os.PathLike, by_key: bool = True) -> list[ImageRow]:
    """The indexed images ``name`` names (``by_key``: or whose key it is, under any root)."""
    def at(root: str, key: str) -> list[ImageRow]:
        row = store.image(root, key)
        return [] if row is None else [row]

    return named(name, at, store.images_with_key if by_key else lambda key: [])


def identical_ids(store: Store, image: str | os.PathLike | bytes) -> set[int]:
    """The ids of the indexed images that are ``image`` itself: the same file (its absolute
    or its resolved path) or a byte-identical copy (the same sha256; given ``bytes``, such
    as an upload, only that). Re-encoded or resized copies are others."""
    def with_sha(sha256: str) -> set[int]:
        twin = store.image_with_sha(sha256)
        return set() if twin is None else {twin["id"]}

    if isinstance(image, bytes):
        return with_sha(hashlib.sha256(image).hexdigest())
    paths = {Path(os.path.abspath(image)), Path(os.path.realpath(image))}
    ids = {r["id"] for path in paths for r in images_named(store, path, by_key=False)}
    try:
        return ids | with_sha(file_sha256(Path(image)))
    except OSError:  # unreadable: the query itself reports it
        return ids


def query_itself(image: object, itself: str | os.PathLike | bytes | None) -> str | os.PathLike | bytes:
    """A query's own file for ``exclude_self``: ``itself`` (a path or bytes), else ``image``
    when that is a file's path; refused when the query is only pixels or features."""
    if itself is None and isinstance(image, (str, os.PathLike)):
        itself = image
    if itself is None:
        raise RetrievalError("exclude_self needs the query's file or its bytes, not only its pixels")
    return itself


def identical_to_query(store: Store, image: object, itself: str | os.PathLike | bytes | None) -> set[int]:
    """What a query's ``exclude_self`` leaves out: the indexed copies of its own file (``query_itself``)."""
    return identical_ids(store, query_itself(image, itself))


def removals_named(store: Store, name: str | os.PathLike) -> list[RemovalRow]:
    """The recorded removals that ``name`` (a file path or a key) names."""
    return named(name, lambda root, key: store.exclusions(root, key), lambda key: store.exclusions(path=key))


def remove(store: Store, ingest: Ingest, paths: Iterable[str | os.PathLike], keep_out: bool) -> list[str]:
    """Forget the images ``paths`` name (all must name one), recording the removals with
    ``keep_out``; their keys."""
    chosen, missing = {}, []
    for p in paths:
        found = images_named(store, p)
        if not found:
            missing.append(str(p))
        chosen.update((r["id"], r) for r in found)
    if missing:
        told = [f"{p} (removed earlier; restore brings it back)" if removals_named(store, p) else shown_name(p) for p in missing]
        raise RetrievalError(f"not in the index: {', '.join(told)}")
    return ingest.forget(list(chosen.values()), keep_out=keep_out)


def restore(store: Store, ingest: Ingest, paths: Iterable[str | os.PathLike], progress: Progress | None) -> AddReport:
    """Forget the recorded removals ``paths`` name and index those files again."""
    chosen: dict[tuple[str, str], None] = {}
    missing = []
    for p in paths:
        found = removals_named(store, p)
        if not found:
            missing.append(str(p))
        chosen.update(((r["root"], r["path"]), None) for r in found)
    if missing:
        raise RetrievalError(f"not removed from the index: {', '.join(map(shown_name, missing))}")
    store.forget_exclusions(chosen)
    report = AddReport.empty()
    for root in sorted({root for root, _ in chosen}):
        base = Path(root)
        report.extend(ingest.add_entries([entry_for(base / key, base) for at, key in chosen if at == root], base, progress))
    return report
