"""What ``query`` and ``serve`` share on a collection of shards: the options, the shards they
name, opening the collection with feedback while Ray starts, and ``query``'s loop over it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from dalf_model import DALFError, ImageError, MaskError
from dalf_retrieval.errors import NoFeaturesError

from .app import console, progress_bar, query_error_message, report_query_error

SHARDS_HELP = ("Search a collection of shards instead of --index-dir: a shard's index directory, or a collection file listing "
               "them (repeatable). The query is extracted here once; each shard is searched by a Ray actor where it lives.")
RAY_ADDRESS_HELP = "With --shards: run the shards' actors on the Ray cluster at ADDRESS (its head's host:port, or auto; default: a new local Ray instance)."


def shard_specs(paths: Optional[list[Path]], collection: Optional[Path] = None) -> list:
    """The shards named: each path a shard's index directory, or (a file) a collection file
    listing them, as ``collection`` is."""
    from dalf_retrieval.distributed import ShardSpec, read_collection_file

    specs = [spec for path in paths or [] for spec in (read_collection_file(path) if path.is_file() else [ShardSpec(str(path.absolute()))])]
    return specs + (read_collection_file(collection) if collection is not None else [])


def open_collection(specs: list, address: Optional[str], weights: Optional[Path]):
    """The collection of ``specs`` on Ray, saying on stderr what is starting meanwhile."""
    from dalf_retrieval.distributed import Collection

    start = time.perf_counter()
    with console.status("starting...") as status:
        collection = Collection(specs, address, weights, progress=lambda what: status.update(f"{what}..."))
    up = [s for s in collection.describe() if s["error"] is None]
    console.print(f"{len(up)} of {len(specs)} shards up, {sum(s['images'] for s in up):,} images, in "
                  f"{time.perf_counter() - start:.1f} s", highlight=False)
    for number, shard in enumerate(collection.describe(), 1):
        state = f"down: {shard['error']}" if shard["error"] else f"{shard['images']:,} images on {shard['node']}"
        console.print(f"  shard {number}: {escape(shard['directory'])} ({escape(state)})", highlight=False, soft_wrap=True)
    return collection


def query_collection(
    collection, queries: list[tuple[Path, Optional[str]]], k: int, mask: Optional[Path], rerank: int, expand: bool,
    exclude_self: bool, refine: bool, confident_only: bool, as_json: bool, quiet: bool, hit_json,
) -> int:
    """``query``'s loop on a collection: each query's hits (with their shard) and the shards
    that did not answer; the number of queries that failed."""
    from dalf_retrieval.distributed import ShardsDownError

    failed, several = 0, len(queries) > 1
    bar, update = progress_bar("querying", quiet or len(queries) < 2)
    with bar:
        for done, (image, problem) in enumerate(queries, 1):
            message, result = None if problem is None else f"{image}: {problem}", None
            try:
                if message is None:
                    result = collection.search(image, k=k, mask=mask, rerank=rerank, expand=expand, exclude_self=exclude_self, refine=refine)
            except (ImageError, MaskError, NoFeaturesError, ShardsDownError) as err:  # this query's own: the others go on
                message = query_error_message(image, err)
            if message is not None:
                failed += 1
                report_query_error(image, message, as_json)
            else:
                hits = [h for h in result.hits if h.confident] if confident_only else result.hits
                _print(image, result, hits, as_json, several, hit_json, first=done == 1)
            update(done, len(queries), str(image))
    return failed


def _print(image: Path, result, hits: list, as_json: bool, several: bool, hit_json, first: bool) -> None:
    """One query's answer: a JSON line with the shards' status, or a line per hit with its
    shard's number; a warning on stderr for each shard that did not answer."""
    for status in result.missing:
        console.print(f"[yellow]warning:[/yellow] {escape(str(image))}: shard {escape(status.directory)} did not answer "
                      f"({escape(status.error or '')}); its images are not in the answer", highlight=False, soft_wrap=True)
    if as_json:
        typer.echo(json.dumps({"query": str(image), "hits": [{**hit_json(h), "shard": h.shard} for h in hits],
                               "shards": [vars(s) for s in result.shards]}))
        return
    if several:
        typer.echo(("" if first else "\n") + f"==> {image} <==")
    reranked = any(h.verified is not None for h in hits)
    if reranked and not any(h.confident for h in hits):
        typer.echo("no confident match: nothing in the shards that answered shares more verified matches with this image "
                   "than unrelated images do" + ("; the closest:" if hits else ""))
    if hits:
        typer.echo(f"{'rank':>4}  {'score':>9}" + (f"  {'verified':>8}  {'sig':>6}  {'hit':<9}" if reranked else "") + "  shard  path  [label]")
    for h in hits:
        verified = "" if h.verified is None else f"  {h.verified:>8}  {h.significance:>6.1f}  {'confident' if h.confident else 'weak':<9}"
        typer.echo(f"{h.rank:>4}  {h.score:>9.4f}{verified}  {h.shard_index + 1:>5}  {h.path}  [{h.label}]")


def refuse_with_shards(**given: object) -> None:
    """Options of a single index that a collection does not take, refused by name."""
    for flag, value in given.items():
        if value:
            raise DALFError(f"{flag} is not available on a collection of shards")
