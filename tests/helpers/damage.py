"""Damage done to an index on purpose, for the tests of how it is refused."""

from __future__ import annotations

import sqlite3


def damage_a_data_page(directory, table: str = "images") -> None:
    """Flip the page-type byte of ``table``'s first page in ``index.sqlite`` (its header stays sound)."""
    connection = sqlite3.connect(directory / "index.sqlite")
    page_size = connection.execute("pragma page_size").fetchone()[0]
    (root_page,) = connection.execute("select rootpage from sqlite_master where name = ?", [table]).fetchone()
    connection.close()
    with open(directory / "index.sqlite", "r+b") as db:
        db.seek((root_page - 1) * page_size)
        kind = db.read(1)[0]
        db.seek((root_page - 1) * page_size)
        db.write(bytes([kind ^ 0xFF]))

