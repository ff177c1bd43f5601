"""The index's SQLite database (written with sqlite-utils, WAL mode).

Tables:
- ``images``: one row per indexed image; ``id`` is the FAISS id. ``words`` holds the
  visual-word histogram (uint32 little-endian, one per word) or NULL until a vocabulary exists.
- ``skipped``: files that were not indexed and why (unreadable, duplicate, ...).
- ``index_info``: key/value description of the index (format, vocabulary, encoding, model).
"""

from __future__ import annotations

import sqlite3
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import sqlite_utils

FORMAT_VERSION = 1


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class Store:
    """Image metadata and index description."""

    def __init__(self, path: Path, read_only: bool = False) -> None:
        self.path = path
        if read_only:
            connection = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        else:
            connection = sqlite3.connect(path)
        self.db = sqlite_utils.Database(connection)
        if not read_only:
            self.db.enable_wal()
            self._create_tables()

    def _create_tables(self) -> None:
        if "images" not in self.db.table_names():
            self.db["images"].create(
                {
                    "id": int,
                    "path": str,
                    "root": str,
                    "label": str,
                    "width": int,
                    "height": int,
                    "n_keypoints": int,
                    "sha256": str,
                    "mask_path": str,
                    "indexed_at": str,
                    "words": bytes,
                },
                pk="id",
                not_null={"path", "root", "sha256"},
            )
            self.db["images"].create_index(["root", "path"], unique=True)
            self.db["images"].create_index(["sha256"])
        if "skipped" not in self.db.table_names():
            self.db["skipped"].create({"root": str, "path": str, "reason": str, "at": str}, pk=("root", "path"))
        if "index_info" not in self.db.table_names():
            self.db["index_info"].create({"key": str, "value": str}, pk="key")

    # index description -------------------------------------------------------------
    def info(self) -> dict[str, str]:
        return {row["key"]: row["value"] for row in self.db["index_info"].rows}

    def set_info(self, **values: object) -> None:
        self.db["index_info"].upsert_all(({"key": k, "value": str(v)} for k, v in values.items()), pk="key")

    # images --------------------------------------------------------------------------
    def image(self, root: str, path: str) -> dict | None:
        rows = list(self.db["images"].rows_where("root = ? and path = ?", [root, path], limit=1))
        return rows[0] if rows else None

    def image_with_sha(self, sha256: str) -> dict | None:
        rows = list(self.db["images"].rows_where("sha256 = ?", [sha256], limit=1))
        return rows[0] if rows else None

    def images(self, root: str | None = None) -> list[dict]:
        where, args = ("root = ?", [root]) if root is not None else (None, [])
        return list(self.db["images"].rows_where(where, args, order_by="id"))

    def images_by_id(self, ids: list[int]) -> dict[int, dict]:
        if not ids:
            return {}
        marks = ",".join("?" * len(ids))
        return {row["id"]: row for row in self.db["images"].rows_where(f"id in ({marks})", ids)}

    def add_image(self, row: dict) -> int:
        with self.db.conn:
            self.db["skipped"].delete_where("root = ? and path = ?", [row["root"], row["path"]])
            return self.db["images"].insert(row).last_pk

    def remove_images(self, ids: list[int]) -> None:
        with self.db.conn:
            for image_id in ids:
                self.db["images"].delete(image_id)

    def set_words(self, words: dict[int, np.ndarray]) -> None:
        with self.db.conn:
            for image_id, counts in words.items():
                self.db["images"].update(image_id, {"words": encode_words(counts)})

    def record_skip(self, root: str, path: str, reason: str) -> None:
        with self.db.conn:
            self.db["skipped"].upsert({"root": root, "path": path, "reason": reason, "at": now()}, pk=("root", "path"))

    def skipped(self) -> list[dict]:
        return list(self.db["skipped"].rows)

    def word_matrix(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(ids, counts) of every image with a histogram, ordered by id."""
        rows = self.db.execute("select id, words from images where words is not null order by id").fetchall()
        ids = np.array([r[0] for r in rows], np.int64)
        counts = np.stack([decode_words(r[1]) for r in rows]) if rows else np.zeros((0, size), np.uint32)
        return ids, counts

    def close(self) -> None:
        self.db.conn.close()


def encode_words(counts: np.ndarray) -> bytes:
    return np.asarray(counts, "<u4").tobytes()


def decode_words(blob: bytes) -> np.ndarray:
    return np.frombuffer(blob, "<u4").astype(np.uint32)
