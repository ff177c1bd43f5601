"""Atomic writes of numpy files; the mechanism itself is ``dalf_model.atomic``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dalf_model.atomic import write_atomically

__all__ = ["save_npy", "save_npz", "write_atomically"]


def save_npz(target: Path, **arrays: object) -> None:
    """``np.savez`` of ``arrays`` to ``target``, atomically."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as out:
            np.savez(out, **arrays)

    write_atomically(target, write)


def save_npy(target: Path, array: np.ndarray) -> None:
    """``np.save`` of ``array`` to ``target``, atomically."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as out:
            np.save(out, array)

    write_atomically(target, write)
