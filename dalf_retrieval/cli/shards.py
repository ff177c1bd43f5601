"""What ``query``, ``identify`` and ``serve`` share on a collection of shards: the options,
the shards they name, and opening the collection with feedback while Ray starts."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from dalf_model import DALFError
from dalf_retrieval.config import SHARD_START_SECONDS

from .app import console

SHARDS_HELP = ("Search a collection of shards instead of --index-dir: a shard's index directory, or a collection file listing "
               "them (repeatable). The query is extracted here once; each shard is searched by a Ray actor where it lives.")
START_TIMEOUT_HELP = "With --shards: seconds to wait for the shards to start; a slower one is down until it answers, then joins."
RAY_ADDRESS_HELP = "With --shards: run the shards' actors on the Ray cluster at ADDRESS (its head's host:port, or auto; default: a new local Ray instance)."
SHARDS = typer.Option(None, "--shards", metavar="PATH", help=SHARDS_HELP)
COLLECTION = typer.Option(None, "--collection", metavar="FILE", help="Search the collection of shards this file lists: one index directory per line (relative to the file), optionally followed by the address of the Ray node that holds it; # starts a comment.")
RAY_ADDRESS = typer.Option(None, "--ray-address", metavar="ADDRESS", help=RAY_ADDRESS_HELP)
START_TIMEOUT = typer.Option(SHARD_START_SECONDS, "--start-timeout", metavar="SECONDS", min=0.001, help=START_TIMEOUT_HELP)


@contextlib.contextmanager
def searched(index_dir: Path, shards: Optional[list[Path]], collection: Optional[Path], address: Optional[str],
             weights: Optional[Path], start_timeout: float, **single_only: object) -> Iterator:
    """What a query command searches: the collection of shards it names (``single_only``:
    its options a collection does not take, refused by name), else the index in ``index_dir``."""
    if shards or collection:
        refuse_with_shards(**single_only)
        with open_collection(shard_specs(shards, collection), address, weights, start_timeout) as opened:
            yield opened
    else:
        from dalf_retrieval.engine import RetrievalEngine

        with RetrievalEngine.open(index_dir, weights=weights) as opened:
            yield opened


def shard_specs(paths: Optional[list[Path]], collection: Optional[Path] = None) -> list:
    """The shards named: each path a shard's index directory, or (a file) a collection file
    listing them, as ``collection`` is."""
    from dalf_retrieval.distributed import ShardSpec, read_collection_file

    specs = [spec for path in paths or [] for spec in (read_collection_file(path) if path.is_file() else [ShardSpec(str(path.absolute()))])]
    return specs + (read_collection_file(collection) if collection is not None else [])


def open_collection(specs: list, address: Optional[str], weights: Optional[Path], start_timeout: float):
    """The collection of ``specs`` on Ray, saying on stderr what is starting meanwhile."""
    from dalf_retrieval.distributed import Collection

    start = time.perf_counter()
    with console.status("starting...") as status:
        collection = Collection(specs, address, weights, start_timeout=start_timeout,
                                progress=lambda what: status.update(f"{what}..."))
    up = [s for s in collection.describe() if s["error"] is None]
    console.print(f"{len(up)} of {len(specs)} shards started, {sum(s['images'] for s in up):,} images, in "
                  f"{time.perf_counter() - start:.1f} s", highlight=False)
    for number, shard in enumerate(collection.describe(), 1):
        state = f"down: {shard['error']}" if shard["error"] else f"{shard['images']:,} images on {shard['node']}"
        console.print(f"  shard {number}: {escape(shard['directory'])} ({escape(state)})", highlight=False, soft_wrap=True)
    return collection


def refuse_with_shards(**given: object) -> None:
    """Options of a single index that a collection does not take, refused by name."""
    for flag, value in given.items():
        if value:
            raise DALFError(f"{flag} is not available on a collection of shards")
