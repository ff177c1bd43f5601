"""The schema of ``index.sqlite`` as named migrations, applied in order by every writer.

The list is the schema's one version: the ``migrations`` table records each applied name, a
writer applies those the database lacks (a later release's new ones), and a reader opens
only a database with every migration of this version applied (``schema_problem`` says why
not). Nothing before the first release is read: its indexes recorded no list, and are
refused with the advice to build the index again. ``features.sqlite`` has one table and no
migrations of its own (``features_store``)."""

from __future__ import annotations

from collections.abc import Callable

import sqlite_utils

Migration = tuple[str, Callable[[sqlite_utils.Database], None]]  # name, apply
APPLIED = "migrations"  # the table of applied migrations' names


def m001_images(db: sqlite_utils.Database) -> None:
    """One row per indexed image; ``id`` is the FAISS id."""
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
    """The change log the vector checkpoint catches up with."""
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
    for name in FILE_COLUMNS:
        db.execute(f"alter table images add column {name} integer")


def m008_path_and_label_indexes(db: sqlite_utils.Database) -> None:
    """Lookups by key under any root, and a label's images page by page."""
    db.execute("create index if not exists images_path on images(path)")
    db.execute("create index if not exists images_label on images(label)")


def m009_indexed_at_index(db: sqlite_utils.Database) -> None:
    """A query filtered by the time images were indexed (``since``) reads only those rows."""
    db.execute("create index if not exists images_indexed_at on images(indexed_at)")


MIGRATIONS: list[Migration] = [
    (f.__name__, f) for f in (m001_images, m002_skipped, m003_index_info, m004_vector_changes, m005_excluded, m006_links,
                              m007_file_stat_and_linked, m008_path_and_label_indexes,
                              m009_indexed_at_index)
]
NAMES = [name for name, _ in MIGRATIONS]


def applied(db: sqlite_utils.Database) -> list[str] | None:
    """The names of the migrations applied, in order; None for a database that keeps no list
    (a new one, or one made before the first release)."""
    if APPLIED not in db.table_names():
        return None
    return [name for (name,) in db.execute(f"select name from {APPLIED} order by rowid")]


def schema_problem(db: sqlite_utils.Database) -> str | None:
    """Why this version cannot read the database's schema (None: it can)."""
    done = applied(db)
    if done is None:
        return "it was made before the first release (it records no schema); build the index again" if db.table_names() \
            else "it has no schema yet"
    if done != NAMES[: len(done)]:
        return f"its schema has migrations this version does not know ({', '.join(n for n in done if n not in NAMES)}): a newer version made it"
    if len(done) < len(NAMES):
        return f"its schema lacks {', '.join(NAMES[len(done):])}: an older version made it; any update (indexing its folder) brings it up to date"
    return None


def migrate(db: sqlite_utils.Database) -> list[str]:
    """Apply, in order, the migrations the database lacks, recording each as it is applied;
    their names. A database this version cannot bring up to date raises ValueError (why)."""
    done = applied(db)
    if done is None:
        if db.table_names():
            raise ValueError(schema_problem(db))
        db.execute(f"create table {APPLIED} (name text primary key, at text)")
        done = []
    if done != NAMES[: len(done)]:
        raise ValueError(schema_problem(db))
    new = []
    for name, apply in MIGRATIONS[len(done):]:
        with db.conn:
            apply(db)
            db.execute(f"insert into {APPLIED} (name, at) values (?, datetime('now'))", [name])
        new.append(name)
    return new
