"""The benchmark's cache of extracted features, one file per set (dataset, method, masks),
written in chunks while the set is extracted, so that an extraction cut short (Ctrl-C, a
session's end) resumes where it stopped: 10,000 distractors take hours of DALF on a small
machine. A complete set is one ``.npz``; its chunks, in a ``.parts`` folder beside it, are
merged into it and removed once the last image is extracted."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from dalf_model import Features

from ..atomic import save_npz

CHUNK_IMAGES = 200  # images a chunk holds: at most this many are extracted again after a stop


def _arrays(features: dict[str, Features], keys: list[str], seconds: float) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {"keys": np.array(keys), "seconds": np.float64(seconds),
                                     "sizes": np.array([features[k].image_size for k in keys], np.int64).reshape(-1, 2)}
    for i, k in enumerate(keys):
        arrays.update({f"k{i}": features[k].keypoints, f"s{i}": features[k].scores, f"d{i}": features[k].descriptors})
    return arrays


def _features(stored: np.lib.npyio.NpzFile, wanted: set[str]) -> dict[str, Features]:
    """The features of the ``wanted`` keys in an opened cache file."""
    return {str(k): Features(stored[f"k{i}"], stored[f"s{i}"], stored[f"d{i}"], tuple(int(v) for v in stored["sizes"][i]))
            for i, k in enumerate(stored["keys"]) if str(k) in wanted}


def complete(cache_file: Path, keys: list[str]) -> tuple[dict[str, Features], float] | None:
    """The features of ``keys`` and the seconds per image from a complete set's file, or None
    when it is missing or lacks one of them (it may hold more: an earlier run's queries)."""
    if not cache_file.is_file():
        return None
    with np.load(cache_file) as stored:
        if not set(keys) <= {str(k) for k in stored["keys"]}:
            return None
        return _features(stored, set(keys)), float(stored["seconds_per_image"])


def parts_folder(cache_file: Path) -> Path:
    return cache_file.with_name(cache_file.name + ".parts")


def resumed(cache_file: Path, keys: list[str]) -> tuple[dict[str, Features], float]:
    """The features of ``keys`` that chunks of a stopped extraction hold, and their seconds."""
    found, seconds, wanted = {}, 0.0, set(keys)
    for chunk in sorted(parts_folder(cache_file).glob("chunk-*.npz")):
        with np.load(chunk) as stored:
            found.update(_features(stored, wanted))
            seconds += float(stored["seconds"])
    return found, seconds


def save_chunk(cache_file: Path, features: dict[str, Features], keys: list[str], seconds: float) -> None:
    """One chunk of an extraction in progress: ``keys``' features, extracted in ``seconds``."""
    folder = parts_folder(cache_file)
    folder.mkdir(parents=True, exist_ok=True)
    save_npz(folder / f"chunk-{len(list(folder.glob('chunk-*.npz'))):05d}.npz", **_arrays(features, keys, seconds))


def save_complete(cache_file: Path, features: dict[str, Features], keys: list[str], per_image: float) -> None:
    """The complete set's file, then its chunks removed."""
    save_npz(cache_file, seconds_per_image=np.float64(per_image), **_arrays(features, keys, per_image * len(keys)))
    shutil.rmtree(parts_folder(cache_file), ignore_errors=True)
