"""What ``query`` and ``serve`` share on a collection of shards: the options, the shards they
name, and opening the collection with feedback while Ray starts."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from rich.markup import escape

from dalf_model import DALFError

from .app import console

SHARDS_HELP = ("Search a collection of shards instead of --index-dir: a shard's index directory, or a collection file listing "
               "them (repeatable). The query is extracted here once; each shard is searched by a Ray actor where it lives.")
START_TIMEOUT_HELP = "With --shards: seconds to wait for the shards to start; a slower one is down until it answers, then joins."
RAY_ADDRESS_HELP = "With --shards: run the shards' actors on the Ray cluster at ADDRESS (its head's host:port, or auto; default: a new local Ray instance)."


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
