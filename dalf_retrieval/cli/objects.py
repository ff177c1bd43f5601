"""The commands that answer with objects rather than images: identify, groups."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Optional

import typer

from dalf_retrieval.config import QueryConfig

from .app import INDEX_DIR, LABELS, SINCE, UNDER, WEIGHTS, app, cli_errors, printable
from .index import photos_to_query, run_queries
from .shards import COLLECTION, RAY_ADDRESS, SHARDS, START_TIMEOUT, searched


@app.command()
@cli_errors
def identify(
    images: list[Path] = typer.Argument(..., metavar="PHOTO", help="Photos to identify, or folders searched recursively for them."),
    k: int = typer.Option(5, "-k", metavar="N", min=1, help="How many objects per photo."),
    mask: Optional[Path] = typer.Option(None, metavar="PATH", help="Object mask of the photo (one photo only; otherwise the <stem>.mask.png beside each is used)."),
    index_dir: Path = INDEX_DIR,
    labels: Optional[list[str]] = LABELS,
    under: str = UNDER,
    since: str = SINCE,
    weights: Optional[Path] = WEIGHTS,
    as_json: bool = typer.Option(False, "--json", help='JSON Lines: one object per photo, {"query": PHOTO, "confident": true|false, "objects": [{"label", "score", "confident", "views": [hits]}]}.'),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar (shown on stderr for several photos)."),
    shards: Optional[list[Path]] = SHARDS,
    collection: Optional[Path] = COLLECTION,
    ray_address: Optional[str] = RAY_ADDRESS,
    start_timeout: float = START_TIMEOUT,
) -> None:
    """Which indexed object each PHOTO shows: its objects (labels) ranked by the evidence of all their views.

    An object's score adds up the significance of its best 3 views' verified matches; it is confident when its best view is among the photo's leading confident hits. An image indexed at the top of its collection (no folder) takes the object of the views its links join it to (see groups), else it is an object of its own.

    On a collection of shards (--shards, --collection) the hits of all shards are grouped by label; a shard that does not answer is named on stderr and the others' objects still come."""
    from dalf_retrieval.grouping import unlabelled_objects
    from dalf_retrieval.identify import IDENTIFY_HITS

    config = QueryConfig(k=max(IDENTIFY_HITS, k), labels=tuple(labels or ()), under=under, since=since).validate()
    queries, _ = photos_to_query(images, mask, "photo")
    with searched(index_dir, shards, collection, ray_address, weights, start_timeout) as index:
        grouped = None if shards or collection else functools.cache(  # a shard's ids are its own: no groups across shards
            lambda: unlabelled_objects({image.id: image.path for image in index.images()}, index.links()))
        failed = run_queries(index, queries, config, mask, as_json, quiet,
                             show=lambda image, result, as_json, several, first: print_objects(image, result, k, as_json, several, first, grouped))
    if failed:
        raise typer.Exit(1)


def print_objects(image: Path, result, most: int, as_json: bool, several: bool, first: bool, grouped) -> None:
    """One photo's objects (``grouped``: the objects of the images without a folder, on
    demand): a JSON line, or a line per object under a header when there are several."""
    from dalf_retrieval.identify import objects

    found = objects(result.hits, grouped)[:most]
    confident = any(o.confident for o in found)
    if as_json:
        typer.echo(json.dumps({"query": str(image), "confident": confident, "objects": [o.as_json() for o in found]}))
        return
    if several:
        typer.echo(("" if first else "\n") + f"==> {image} <==")
    if not confident:
        typer.echo("no confident object: no view of any indexed object shares more verified matches with this photo than unrelated images do"
                   + ("; the closest:" if found else ""))
    if found:
        typer.echo(f"{'rank':>4}  {'score':>7}  {'views':>5}  {'best':>5}  {'object':<9}  label  (best view)")
    for rank, o in enumerate(found, 1):
        best = o.views[0]
        verdict = "confident" if o.confident else "weak" if o.confident is False else "-"
        typer.echo(f"{rank:>4}  {o.score:>7.1f}  {len(o.views):>5}  {best.verified if best.verified is not None else '-':>5}  "
                   f"{verdict:<9}  {printable(o.label)}  ({printable(best.path)})")


@app.command()
@cli_errors
def groups(
    index_dir: Path = INDEX_DIR,
    min_size: int = typer.Option(2, "--min-size", metavar="N", min=2, help="Views a group has at least."),
    sheets: Optional[Path] = typer.Option(None, "--sheets", metavar="DIR", help="Also write a contact sheet per group into this folder (group_0001.jpg, ...)."),
    as_json: bool = typer.Option(False, "--json", help='One JSON object: {"images", "alone", "groups": [{"ids", "paths", "labels": {label: images}}]}.'),
) -> None:
    """The objects of a collection, found without its labels: its views grouped by the verified links made at indexing.

    Links are taken strongest first: a view joins a group on one link, two groups of several views merge once 4 links join them (one chance link between two objects does not merge them); an image linked to none is an object of its own ('alone'). The groups follow the index as images are added and removed, with no rebuild."""
    from dalf_retrieval.engine import RetrievalEngine
    from dalf_retrieval.grouping import described, groups as grouped

    with RetrievalEngine.open(index_dir) as engine:
        images = {image.id: image for image in engine.images()}
        found = grouped(images, engine.links(), min_size)
    if sheets is not None:
        from dalf_retrieval.sheets import write_sheets

        write_sheets([[images[i].absolute_path for i in group] for group in found], sheets)
    answer = described(images, found)
    if as_json:
        typer.echo(json.dumps(answer))
        return
    typer.echo(f"{len(found)} groups of {min_size} views or more among {answer['images']} images ({answer['alone']} alone)"
               + (f"; contact sheets -> {sheets}" if sheets is not None and found else ""))
    for n, group in enumerate(answer["groups"], 1):
        labels = list(group["labels"].items())
        named = ", ".join(f"{printable(label)} ({count})" for label, count in labels[:3]) + (", ..." if len(labels) > 3 else "")
        typer.echo(f"{n:>5}  {len(group['ids']):>5} views  {named}")
