"""The schema of ``index.sqlite`` as named migrations, applied in order by every writer.

Each migration brings the database from the schema before it to the schema after it, and
knows from the schema itself whether it has been applied (indexes made by earlier versions
recorded no migration list), so applying them all is safe on a new database and on one of
any older format. Readers never migrate: they read what is there and treat a table an older
index lacks as empty (``Store``'s readers check ``has_table``). ``features.sqlite`` has one
table and no migrations of its own (``features_store``)."""

from __future__ import annotations

from collections.abc import Callable

import sqlite_utils

Migration = tuple[str, Callable[[sqlite_utils.Database], bool], Callable[[sqlite_utils.Database], None]]  # name, applied?, apply


def _has(table: str) -> Callable[[sqlite_utils.Database], bool]:
    return lambda db: table in db.table_names()


def m001_images(db: sqlite_utils.Database) -> None:
    """One row per indexed image; ``id`` is the FAISS id (format 1)."""
    db["images"].create(
        {"id": int, "path": str, "root": str, "label": str, "width": int, "height": int, "n_keypoints": int,
         "sha256": str, "mask_path": str, "indexed_at": str, "words": bytes},
        pk="id", not_null={"path", "root", "sha256"},
    )
    db["images"].create_index(["root", "path"], unique=True)
    db["images"].create_index(["sha256"])


def m002_skipped(db: sqlite_utils.Database) -> None:
    """Files that were not indexed, and why."""
    db["skipped"].create({"root": str, "path": str, "reason": str, "at": str}, pk=("root", "path"))


def m003_index_info(db: sqlite_utils.Database) -> None:
    """The key/value description of the index."""
    db["index_info"].create({"key": str, "value": str}, pk="key")


def m004_vector_changes(db: sqlite_utils.Database) -> None:
    """The change log the vector checkpoint catches up with (format 2)."""
    db.execute("create table vector_changes (seq integer primary key autoincrement, image_id integer not null, change integer not null)")


def m005_excluded(db: sqlite_utils.Database) -> None:
    """Files removed on purpose, which indexing their folder leaves out."""
    db["excluded"].create({"root": str, "path": str, "at": str}, pk=("root", "path"))


def m006_links(db: sqlite_utils.Database) -> None:
    """Verified links between indexed images, one row each way."""
    db.execute(
        "create table links (image_id integer not null, other_id integer not null, verified integer not null,"
        " primary key (image_id, other_id)) without rowid"
    )


FILE_COLUMNS = ("file_size", "file_mtime_ns", "linked")  # a quick check before hashing; whether an image's links are made


def m007_file_stat_and_linked(db: sqlite_utils.Database) -> None:
    """The file's size and time (re-indexing reads no unchanged file) and ``linked``."""
    columns = db["images"].columns_dict
    for name in FILE_COLUMNS:
        if name not in columns:
            db.execute(f"alter table images add column {name} integer")


def m008_path_and_label_indexes(db: sqlite_utils.Database) -> None:
    """Lookups by key under any root, and a label's images page by page."""
    db.execute("create index if not exists images_path on images(path)")
    db.execute("create index if not exists images_label on images(label)")


MIGRATIONS: list[Migration] = [
    ("m001_images", _has("images"), m001_images),
    ("m002_skipped", _has("skipped"), m002_skipped),
    ("m003_index_info", _has("index_info"), m003_index_info),
    ("m004_vector_changes", _has("vector_changes"), m004_vector_changes),
    ("m005_excluded", _has("excluded"), m005_excluded),
    ("m006_links", _has("links"), m006_links),
    ("m007_file_stat_and_linked", lambda db: set(FILE_COLUMNS) <= set(db["images"].columns_dict), m007_file_stat_and_linked),
    ("m008_path_and_label_indexes", lambda db: {"images_path", "images_label"} <= {i.name for i in db["images"].indexes},
     m008_path_and_label_indexes),
]


def migrate(db: sqlite_utils.Database) -> list[str]:
    """Apply, in order, the migrations the database lacks; their names."""
    applied = []
    for name, done, apply in MIGRATIONS:
        if not done(db):
            apply(db)
            applied.append(name)
    return applied
