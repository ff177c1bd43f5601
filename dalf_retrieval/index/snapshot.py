"""A consistent copy of a live index: what the index held at one change of its database,
taken while a writer adds and removes images and readers query.

The databases are copied with SQLite's online backup, each in one step, so each copy is one
committed state. ``index.sqlite`` is copied first, ``features.sqlite`` after it: the writer
stores an image's features before its row and deletes them after the row, so the features
copy holds every row's features unless an image was removed in between, which the copy is
checked for (and taken again, as is a copy made while a new vocabulary's vectors were being
written). The features of images added meanwhile are deleted from the copy, which names its
source in its description (``snapshot_of``): taken during an update, it holds images whose
links that update had yet to make, which ``check`` then reports as pending, not as damage. The vocabulary and the vector checkpoint the database copy names are opened before it
is made (a file opened stays readable after a writer replaces it) or, when newer, after it;
codecs are only ever added. Everything is written into a hidden folder beside the
destination, synced, and renamed onto it: a snapshot cut short, even by SIGKILL, leaves no
destination (the hidden folder is removed by the next snapshot to that destination).
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from ..errors import RetrievalError
from .directory import DB_FILE, FEATURES_DB, index_exists
from .store import connect_read_only, now

ATTEMPTS = 6  # copies tried before a snapshot gives up on an index that changes under each one
RETRY_SECONDS = 0.1  # the wait before the second try, doubled before each later one (3.1 s in all)
SNAPSHOT_KEY = "snapshot_of"  # in the copy's description: its source, change and time
PARTIAL = ".{name}.snapshot-{pid}"  # the folder a snapshot is made in, beside its destination


@dataclass(frozen=True)
class Snapshot:
    """What a snapshot holds: the source's change (``generation``) it shows, its images,
    its size, and how many copies it took (more than one: the index changed under one)."""

    destination: Path
    generation: int
    images: int
    bytes: int
    attempts: int


def take_snapshot(source: Path, destination: Path) -> Snapshot:
    """Copy the index in ``source`` to ``destination`` (which must not exist) as it was at one
    change, whatever writes to it meanwhile."""
    source, destination = Path(source), Path(destination)
    if not index_exists(source):
        raise RetrievalError(f"{source}: no index to snapshot here")
    if destination.exists():
        raise RetrievalError(f"{destination}: already exists; a snapshot is written to a new directory")
    if destination.resolve().is_relative_to(source.resolve()):
        raise RetrievalError(f"{destination}: inside the index it would copy; choose a directory outside {source}")
    destination.parent.mkdir(parents=True, exist_ok=True)
    _remove_abandoned(destination)
    partial = destination.parent / PARTIAL.format(name=destination.name, pid=os.getpid())
    try:
        for attempt in range(1, ATTEMPTS + 1):
            if attempt > 1:
                time.sleep(RETRY_SECONDS * 2 ** (attempt - 2))
            shutil.rmtree(partial, ignore_errors=True)
            partial.mkdir()
            copied = _copy(source, partial)
            if copied is not None:
                generation, images = copied
                size = sum(f.stat().st_size for f in partial.iterdir())
                _sync_folder(partial)
                os.rename(partial, destination)
                _sync_folder(destination.parent)
                return Snapshot(destination, generation, images, size, attempt)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    raise RetrievalError(f"{source}: the index changed under each of {ATTEMPTS} copies; snapshot it again when it is quieter")


def _copy(source: Path, partial: Path) -> tuple[int, int] | None:
    """One try: the databases and the files they name copied into ``partial``; the copy's
    generation and image count, or None when a writer's change made it inconsistent."""
    held = _open_files(source)  # before the database: a writer may replace them after it
    try:
        _backup(source / DB_FILE, partial / DB_FILE)
        named = _named_files(partial / DB_FILE)
        if (source / FEATURES_DB).exists():
            _backup(source / FEATURES_DB, partial / FEATURES_DB)
        for name in (*named, *(p.name for p in source.glob("codec-*.npz"))):
            if not _copy_file(held.get(name), source / name, partial / name):
                return None  # named by the copy, replaced and deleted since: the index moved on
    finally:
        for handle in held.values():
            handle.close()
    index = sqlite3.connect(partial / DB_FILE)
    try:
        info = dict(index.execute("select key, value from index_info"))
        shas = [sha for (sha,) in index.execute("select sha256 from images")]
        if shas and not info.get("vocabulary_file"):
            raise RetrievalError(f"{source}: the index is being built (its first images have no vocabulary yet); "
                                 "snapshot it once that update has finished")
        if "vectors_checkpoint" in info and info.get("vectors_vocabulary") != info.get("vocabulary_file"):
            return None  # a new vocabulary whose vectors are being written: a moment later, they are
        with index:  # the copy says what it is (the generation stays the source's)
            index.execute("insert or replace into index_info (key, value) values (?, ?)",
                          (SNAPSHOT_KEY, f"{source.resolve()} at change {info['generation']}, {now()}"))
    finally:
        index.close()
    if (shas or (partial / FEATURES_DB).exists()) and not _keep_only(partial / FEATURES_DB, set(shas)):
        return None
    return int(info["generation"]), len(shas)


def _open_files(source: Path) -> dict[str, BinaryIO]:
    """The vocabularies and vector checkpoints there now, opened."""
    held = {}
    for path in [*source.glob("vocabulary-*.npy"), *source.glob("vectors-*.faiss"), *source.glob("vectors-*.npz")]:
        try:
            held[path.name] = open(path, "rb")
        except FileNotFoundError:  # replaced between the listing and the opening
            continue
    return held


def _backup(source: Path, target: Path) -> None:
    """An online backup of an SQLite database in one step: one committed state."""
    reader = connect_read_only(source)
    writer = sqlite3.connect(target)
    try:
        reader.backup(writer)
        writer.execute("pragma wal_checkpoint(truncate)")
    finally:
        writer.close()
        reader.close()


def _named_files(database: Path) -> list[str]:
    """The vocabulary and checkpoint files the copied database's description names."""
    db = sqlite3.connect(database)
    try:
        info = dict(db.execute("select key, value from index_info"))
    finally:
        db.close()
    names = [info["vocabulary_file"]] if info.get("vocabulary_file") else []
    if "vectors_checkpoint" in info:
        names += [f"vectors-{info['vectors_checkpoint']}.faiss", f"vectors-{info['vectors_checkpoint']}.npz"]
    return names


def _copy_file(held: BinaryIO | None, path: Path, target: Path) -> bool:
    """Copy an immutable file of the index from its open handle, or from ``path`` (False: gone)."""
    try:
        handle = held or open(path, "rb")
    except FileNotFoundError:
        return False
    try:
        handle.seek(0)
        with open(target, "wb") as out:  # synced with the rest of the copy before it is published (_sync_folder)
            shutil.copyfileobj(handle, out, 1 << 20)
    finally:
        if held is None:
            handle.close()
    return True


def _keep_only(features: Path, needed: set[str]) -> bool:
    """Delete the copied features no copied row uses; False if a row's are missing."""
    if not features.exists():
        return False
    db = sqlite3.connect(features)
    try:
        stored = {sha for (sha,) in db.execute("select sha256 from features")}
        if needed - stored:
            return False
        if stored - needed:
            with db:
                db.executemany("delete from features where sha256 = ?", [(sha,) for sha in stored - needed])
            db.execute("vacuum")
    finally:
        db.close()
    return True


def _sync_folder(folder: Path) -> None:
    """fsync each file in ``folder`` and the folder itself, so the rename publishes them whole."""
    for path in folder.iterdir():
        if path.is_file():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _remove_abandoned(destination: Path) -> None:
    """The hidden folders of snapshots to ``destination`` whose process is gone."""
    for folder in destination.parent.glob(PARTIAL.format(name=destination.name, pid="*")):
        pid = folder.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
