"""An index as formats 1 and 2 stored its features: one ``features/<sha[:2]>/<sha256>.npz``
per image (format 1 with float32 descriptors, format 2 float16) and no ``features.sqlite``."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from dalf_retrieval.index.directory import FEATURES_DB
from dalf_retrieval.index.features_store import FeatureStore, decode_features


def to_legacy_layout(directory: Path, descriptors: type = np.float16) -> list[Path]:
    """Move every stored row of the (closed) index in ``directory`` into its legacy file;
    returns the files written."""
    db = sqlite3.connect(directory / FEATURES_DB)
    rows = db.execute("select sha256, data from features order by id").fetchall()
    db.close()
    store, written = FeatureStore(directory), []
    for sha, blob in rows:
        keypoints, scores, stored, _ = decode_features(blob)
        path = store.legacy_path(sha)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, keypoints=keypoints, scores=scores, descriptors=stored.astype(descriptors))
        written.append(path)
    for name in (FEATURES_DB, FEATURES_DB + "-wal", FEATURES_DB + "-shm"):
        (directory / name).unlink(missing_ok=True)
    return written
