"""The schema of index.sqlite as named migrations: in order, each once, from any older schema."""

from __future__ import annotations

import sqlite3

import sqlite_utils

from dalf_retrieval.index.migrations import FILE_COLUMNS, MIGRATIONS, migrate
from dalf_retrieval.index.store import Store

NAMES = [name for name, _, _ in MIGRATIONS]


def test_a_new_database_gets_every_migration_in_order_and_then_none():
    db = sqlite_utils.Database(sqlite3.connect(":memory:"))
    assert migrate(db) == NAMES == sorted(NAMES)
    assert migrate(db) == []
    assert set(FILE_COLUMNS) <= set(db["images"].columns_dict)
    assert {"images", "skipped", "index_info", "vector_changes", "excluded", "links"} <= set(db.table_names())


def test_each_older_schema_gets_only_what_it_lacks(tmp_path):
    for upto in range(len(MIGRATIONS)):  # a database made by a version that knew the first `upto` migrations
        db = sqlite_utils.Database(sqlite3.connect(":memory:"))
        for _, _, apply in MIGRATIONS[:upto]:
            apply(db)
        assert migrate(db) == NAMES[upto:]


def test_a_format_1_schema_opened_by_a_writer_is_brought_up_to_date(tmp_path):
    path = tmp_path / "index.sqlite"
    db = sqlite_utils.Database(sqlite3.connect(path))
    for _, _, apply in MIGRATIONS[:3]:  # format 1: images, skipped, index_info
        apply(db)
    db["images"].insert({"id": 1, "path": "a.png", "root": "/r", "sha256": "x"})
    db.conn.commit()
    db.close()
    reader = Store(path, read_only=True)
    assert not reader.has_table("links") and reader.links_of([1]) == {} and reader.exclusions() == []  # readers never migrate
    reader.close()
    writer = Store(path)
    assert writer.has_table("links") and writer.has_table("excluded") and writer.images()[0]["path"] == "a.png"
    writer.close()
