"""The schema of index.sqlite as named migrations: the list is the one version, applied in
order by writers, each once, recorded; readers open only the schema of this version."""

from __future__ import annotations

import sqlite3

import pytest
import sqlite_utils

from dalf_retrieval.errors import IncompatibleIndexError
from dalf_retrieval.index.migrations import APPLIED, FILE_COLUMNS, MIGRATIONS, NAMES, applied, migrate, schema_problem
from dalf_retrieval.index.store import Store


def database(path=":memory:") -> sqlite_utils.Database:
    return sqlite_utils.Database(sqlite3.connect(path))


def made_by_an_older_version(db: sqlite_utils.Database, upto: int) -> None:
    """The schema a version that knew the first ``upto`` migrations left."""
    db.execute(f"create table {APPLIED} (name text primary key, at text)")
    for name, apply in MIGRATIONS[:upto]:
        apply(db)
        db.execute(f"insert into {APPLIED} (name) values (?)", [name])
    db.conn.commit()


def test_a_new_database_gets_every_migration_in_order_recorded_and_then_none():
    db = database()
    assert migrate(db) == NAMES == sorted(NAMES) and applied(db) == NAMES and schema_problem(db) is None
    assert migrate(db) == []
    assert set(FILE_COLUMNS) <= set(db["images"].columns_dict)
    assert {"images", "skipped", "index_info", "vector_changes", "excluded", "links"} <= set(db.table_names())


def test_each_older_schema_gets_only_what_it_lacks():
    for upto in range(1, len(MIGRATIONS)):
        db = database()
        made_by_an_older_version(db, upto)
        assert "an older version made it" in schema_problem(db)
        assert migrate(db) == NAMES[upto:] and applied(db) == NAMES


def test_readers_refuse_an_older_schema_and_a_writer_brings_it_up_to_date(tmp_path):
    path = tmp_path / "index.sqlite"
    db = database(path)
    made_by_an_older_version(db, 3)
    db["images"].insert({"id": 1, "path": "a.png", "root": "/r", "sha256": "x"})
    db.conn.commit()
    db.close()
    with pytest.raises(IncompatibleIndexError, match="lacks m004_vector_changes.*any update .* brings it up to date"):
        Store(path, read_only=True)
    writer = Store(path)
    assert writer.schema() == NAMES[-1] and writer.images()[0]["path"] == "a.png" and writer.links_of([1]) == {}
    writer.close()
    reader = Store(path, read_only=True)
    assert reader.exclusions() == [] and reader.schema() == NAMES[-1]
    reader.close()


def test_a_schema_before_the_first_release_or_from_a_newer_version_is_refused(tmp_path):
    unreleased = tmp_path / "unreleased.sqlite"
    db = database(unreleased)
    for _, apply in MIGRATIONS[:3]:  # the tables, and no list of migrations
        apply(db)
    db.conn.commit()
    db.close()
    for read_only in (True, False):
        with pytest.raises(IncompatibleIndexError, match="before the first release.*build the index again"):
            Store(unreleased, read_only=read_only)
    newer = tmp_path / "newer.sqlite"
    Store(newer).close()
    db = database(newer)
    db.execute(f"insert into {APPLIED} (name) values ('m999_later')")
    db.conn.commit()
    db.close()
    for read_only in (True, False):
        with pytest.raises(IncompatibleIndexError, match="m999_later.*a newer version made it"):
            Store(newer, read_only=read_only)
