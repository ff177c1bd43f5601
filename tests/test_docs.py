"""The docs that cannot be generated say what the code does: the settings they list are the
dataclasses' fields, and the outputs they show have today's columns and JSON keys."""

from __future__ import annotations

import json
import re
from dataclasses import fields
from pathlib import Path

from typer.testing import CliRunner

from dalf_retrieval.cli import app
from dalf_retrieval.config import IndexConfig, QueryConfig
from dalf_retrieval.samples import make_sample_collection
from dalf_retrieval.server import ServerSettings

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_the_api_page_lists_every_index_and_query_setting():
    text = (DOCS / "api.md").read_text()
    listed = re.search(r"\(`IndexConfig`: ([^)]*)\)", text).group(1)
    assert [name.strip() for name in listed.split(",")] == [f.name for f in fields(IndexConfig)]
    query = text[text.index("**`QueryConfig`**"):text.index("**`QueryResult`**")]
    assert all(f"`{f.name}`" in query for f in fields(QueryConfig))


def test_the_service_and_shards_pages_name_the_time_limits():
    assert "request_seconds" in (DOCS / "service.md").read_text()
    assert "shard_start_seconds" in (DOCS / "shards.md").read_text() and "--start-timeout" in (DOCS / "shards.md").read_text()
    assert {f.name for f in fields(ServerSettings)} >= {"request_seconds", "shard_start_seconds"}


def test_the_guides_query_outputs_have_the_columns_and_keys_the_cli_prints(tmp_path):
    photos = tmp_path / "photos"
    make_sample_collection(photos, objects_per_photo=1, views=2)
    index = ["--index-dir", str(tmp_path / "idx")]
    CliRunner().invoke(app, ["index", str(photos), *index, "--method", "sift", "--vocab-size", "20", "--sample", "1000", "-q"])
    text = CliRunner().invoke(app, ["query", str(photos / "flower_0" / "view0.png"), *index, "-k", "2"]).stdout
    answer = json.loads(CliRunner().invoke(app, ["query", str(photos / "flower_0" / "view0.png"), *index, "-k", "2", "--json"]).stdout)
    header = text.splitlines()[0]
    guide = (DOCS / "guide.md").read_text()
    shown_headers = [line for line in guide.splitlines() if line.startswith("rank ") and "verified" in line]
    assert shown_headers and all(line == header for line in shown_headers), (header, shown_headers)
    lines = [line for line in guide.splitlines() if line.startswith('{"query"')]
    shown = [json.loads(line) for line in lines if "..." not in line]
    assert len(shown) >= 3 and all(line.keys() == answer.keys() for line in shown)
    assert all(hit.keys() == answer["hits"][0].keys() for line in shown for hit in line["hits"])
    keys = set(answer) | set(answer["hits"][0])
    assert all(keys <= set(re.findall(r'"(\w+)":', line)) for line in lines if "..." in line)  # shortened ones, as far as they go
