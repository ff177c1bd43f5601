"""The index's commands: index, query, match, info, remove, restore, list, check, snapshot."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from dalf_model import DALFError, ImageError, MaskError
from dalf_retrieval.errors import NoFeaturesError
from dalf_retrieval.config import DEFAULT_BORDER_MARGIN, MATCH_LINES, QueryConfig

from .app import (INDEX_DIR, LABELS, PRECISION_HELP, SINCE, UNDER, WEIGHTS, app, cli_errors, console, printable, progress_bar,
                  query_error_message, report_query_error)
from .shards import COLLECTION, RAY_ADDRESS, SHARDS, START_TIMEOUT, searched


@app.command()
@cli_errors
def index(
    db_dir: Path = typer.Argument(..., metavar="DB_DIR", help="Folder of images to index (recursively)."),
    index_dir: Path = INDEX_DIR,
    method: Optional[str] = typer.Option(None, metavar="NAME", help="Local features: dalf, sift, orb or akaze (new index: dalf)."),
    vocab_size: Optional[int] = typer.Option(None, metavar="N", help="Visual words in the vocabulary (new index: 2000, fewer while the collection is small)."),
    sample: Optional[int] = typer.Option(None, metavar="N", help="Descriptors sampled evenly over the images to train it (new index: 100000)."),
    encoding: Optional[str] = typer.Option(None, metavar="NAME", help="Histogram encoding: sqrt-tfidf, tfidf or paper (new index: sqrt-tfidf)."),
    search: Optional[str] = typer.Option(None, metavar="KIND", help="exact, compressed (IVF-PQ, for millions of images) or auto (new index: auto = compressed from 50,000 images)."),
    precision: Optional[str] = typer.Option(None, metavar="NAME", help=PRECISION_HELP + " New index: auto."),
    mask_margin: Optional[int] = typer.Option(None, metavar="PX", help="Keep keypoints this many pixels inside their mask (new index: 0)."),
    max_side: Optional[int] = typer.Option(None, metavar="PX", help="Extract from images downscaled to this longer side, keypoints in original pixels (new index: 1600; 0: full size)."),
    border_margin: Optional[int] = typer.Option(None, metavar="PX", help="Drop keypoints this many pixels from the image border, before the top-k cut (new index: 16; 0: keep them)."),
    links: Optional[int] = typer.Option(None, metavar="N", help="Verify each new image against this many candidates and link it to the views it matches confidently; queries follow the links (new index: 20; 0: no links)."),
    stored_features: Optional[str] = typer.Option(None, metavar="KIND", help="What re-ranking reads per image: compact (about 14 KB: the best 384 keypoints, product-quantised descriptors; once the index holds 50,000 keypoints), full (about 270 KB) or opq<bytes>x<keypoints> (new index: compact)."),
    rebuild_vocab: bool = typer.Option(False, "--rebuild-vocab", help="Retrain the vocabulary from the stored features."),
    prune: bool = typer.Option(True, help="Forget indexed files that are no longer in DB_DIR."),
    exclude: Optional[list[str]] = typer.Option(
        None, "--exclude", metavar="PATTERN",
        help="Leave out images matching this glob, for this run (repeatable): without '/' it matches any file or folder name "
             "('*.tif', 'thumbs'), with '/' the path from DB_DIR ('raw/2019-*'). Indexed ones stay; 'remove' them.",
    ),
    include_removed: bool = typer.Option(False, "--include-removed", help="Index again the files of DB_DIR removed earlier with 'remove', which are otherwise left out."),
    weights: Optional[Path] = WEIGHTS,
    use_ray: bool = typer.Option(False, "--ray", help='Decode and extract on a new local Ray instance, one worker per core (needs pip install "dalf-retrieval\\[ray]").'),  # the backslash: [ray] is not rich markup
    ray_address: Optional[str] = typer.Option(None, "--ray-address", metavar="ADDRESS", help="Decode and extract on the Ray cluster at ADDRESS (its head's host:port, or auto); implies --ray."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Index (or update the index of) every image under DB_DIR.

    Files removed with 'remove' stay out (--include-removed or 'restore' brings them back), as do those matching an --exclude pattern; the summary counts both as excluded."""
    from dalf_retrieval.engine import RetrievalEngine

    if not db_dir.is_dir():
        raise DALFError(f"{db_dir}: not a directory")
    on_ray = use_ray or ray_address is not None
    if on_ray:
        from dalf_retrieval.distributed import import_ray, index_folder_on_ray

        import_ray()  # without the extra, fail before an index is created
    start = time.perf_counter()
    given = {"method": method, "vocab_size": vocab_size, "sample": sample, "encoding": encoding, "search": search,
             "precision": precision, "mask_margin": mask_margin, "max_side": max_side, "border_margin": border_margin,
             "links": links, "stored_features": stored_features}
    scope = {"prune": prune, "exclude": exclude or (), "include_removed": include_removed}
    with RetrievalEngine.open_or_create(index_dir, weights=weights, **{k: v for k, v in given.items() if v is not None}) as engine:
        bar, update = progress_bar("indexing", quiet)
        with bar:
            if on_ray:
                report = index_folder_on_ray(engine, db_dir, ray_address, progress=update, **scope)
            else:
                report = engine.index_folder(db_dir, progress=update, **scope)
        if rebuild_vocab:
            engine.rebuild_vocabulary()
    seconds = time.perf_counter() - start
    for key, reason in report.skipped.items():
        console.print(f"[yellow]skipped[/yellow] {escape(key)}: {escape(reason)}", highlight=False)
    excluded = f", {len(report.excluded)} excluded" if report.excluded else ""
    moved = f", {len(report.moved)} moved here (their features kept)" if report.moved else ""
    typer.echo(
        f"{len(report.added)} indexed, {len(report.unchanged)} unchanged{moved}, {len(report.skipped)} skipped, "
        f"{len(report.removed)} gone from disk{excluded} in {seconds:.1f} s -> {index_dir}"
    )


def photos_to_query(images: list[Path], mask: Optional[Path], what: str) -> tuple[list[tuple[Path, str | None]], bool]:
    """The photos ``images`` names (``query_files``), and whether they are several (or come
    from folders), which a given ``mask`` cannot go with (``what``: how the command names a photo)."""
    queries = query_files(images)
    several = len(queries) > 1 or any(image.is_dir() for image in images)
    if mask is not None and several:
        raise DALFError(f"--mask goes with one {what}; with several, each uses the <stem>.mask.png beside it")
    return queries, several


def query_files(arguments: list[Path]) -> list[tuple[Path, str | None]]:
    """The query files the arguments name, each with why it cannot be queried (None: it
    can): a file as given, a folder's images as indexing finds them (masks left out)."""
    from dalf_retrieval.scan import scan_images

    queries: list[tuple[Path, str | None]] = []
    for argument in arguments:
        if argument.is_dir():
            found = [(argument / entry.key, None) for entry in scan_images(argument)]
            queries += found or [(argument, "no images in this folder")]
        else:
            problem = None if argument.is_file() else "not a regular file" if argument.exists() else "no such file"
            queries.append((argument, problem))
    return queries


@app.command()
@cli_errors
def query(
    images: list[Path] = typer.Argument(..., metavar="IMAGE", help="Query images, or folders searched recursively for them (*.mask.png files are masks, not queries)."),
    k: int = typer.Option(QueryConfig.k, "-k", metavar="N", min=1, help="How many results per query."),
    mask: Optional[Path] = typer.Option(None, metavar="PATH", help="Object mask of the query image (one query only; otherwise the <stem>.mask.png beside each is used)."),
    index_dir: Path = INDEX_DIR,
    rerank: int = typer.Option(QueryConfig.rerank, metavar="N", help="Re-score this many first-stage candidates by verified local matches (0: the paper's plain BoVW ranking)."),
    expand: bool = typer.Option(False, "--expand", help="Query expansion from verified results: a second search with the best verified hits added to the query (slower, finds more views)."),
    exclude_self: bool = typer.Option(False, "--exclude-self", help="Leave each query's own image out of its results: the same file, or a byte-identical copy, indexed; still K results."),
    explain: Optional[Path] = typer.Option(None, metavar="DIR", help="Write a picture of the verified matches with each hit into this folder (a subfolder per query when there are several)."),
    refine: bool = typer.Option(QueryConfig.refine, "--refine/--no-refine", help="Query a second time, enlarged: a masked query's mask box; a photo without a mask, the region its confident best hit's matches cover, else the whole photo (finds more views of a small object)."),
    regions: bool = typer.Option(QueryConfig.regions, "--regions/--no-regions", help="A photo without a mask: shortlist by the vectors of its regions too (finds small objects in clutter)."),
    confident_only: bool = typer.Option(False, "--confident-only", help="Show only confident hits: verified matches beyond what unrelated images reach."),
    labels: Optional[list[str]] = LABELS,
    under: str = UNDER,
    since: str = SINCE,
    weights: Optional[Path] = WEIGHTS,
    as_json: bool = typer.Option(False, "--json", help='JSON Lines: one object per query, {"query": IMAGE, "confident": true|false, "hits": [...]}, or {"query": IMAGE, "error": why}; on a collection, each hit with its "shard" and the "shards" that answered or not.'),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar (shown on stderr for several queries)."),
    shards: Optional[list[Path]] = SHARDS,
    collection: Optional[Path] = COLLECTION,
    ray_address: Optional[str] = RAY_ADDRESS,
    start_timeout: float = START_TIMEOUT,
) -> None:
    """The K indexed images most similar to each IMAGE, the model loaded once.

    A query that fails (unreadable, no keypoints) is reported, on stderr and as an error line with --json, and the others go on; the exit code is then 1.

    On a collection of shards (--shards, --collection) the hits of all shards are merged by score, each naming its shard; a shard that does not answer is named on stderr (and in --json) and the others' hits still come, exit code 0; --explain is not available there."""
    config = QueryConfig(k=k, rerank=rerank, expand=expand, refine=refine, exclude_self=exclude_self,
                         confident_only=confident_only, regions=regions, labels=tuple(labels or ()), under=under, since=since).validate()
    queries, several = photos_to_query(images, mask, "query image")
    with searched(index_dir, shards, collection, ray_address, weights, start_timeout, **{"--explain": explain}) as index:
        failed = run_queries(index, queries, config, mask, as_json, quiet, explain)
    if failed and several:
        console.print(f"{failed} of {len(queries)} queries failed", highlight=False)
    if failed:
        raise typer.Exit(1)


def run_queries(searched, queries: list[tuple[Path, str | None]], config, mask: Optional[Path], as_json: bool, quiet: bool,
                explain: Optional[Path] = None, show=None) -> int:
    """``query``'s loop (and ``identify``'s, whose ``show`` prints an answer in place of
    ``print_result``), on an index or a collection of shards (``searched``: either, with its
    ``query``): each query answered or its error reported, the others going on; the number
    of queries that failed."""
    from dalf_retrieval.distributed.shards import ShardsDownError

    failed, several = 0, len(queries) > 1
    folders = explain_folders([image for image, _ in queries]) if explain is not None and several else {}
    bar, update = progress_bar("querying", quiet or len(queries) < 2)
    with bar:
        for done, (image, problem) in enumerate(queries, 1):
            message = None if problem is None else f"{image}: {problem}"
            try:
                if message is None:
                    result = searched.query(image, config, mask=mask)
            except (ImageError, MaskError, NoFeaturesError, ShardsDownError) as err:  # this query's own: the others go on
                message = query_error_message(image, err)
            if message is not None:
                failed += 1
                report_query_error(image, message, as_json)
            else:
                if explain is not None:
                    _explain(searched, image, result, explain / folders[image] if several else explain)
                (show or print_result)(image, result, as_json, several, first=done == 1)
            update(done, len(queries), str(image))
    return failed


def explain_folders(images: list[Path]) -> dict[Path, str]:
    """Each query's subfolder of the match pictures: its file's name without the suffix,
    never hidden (no leading dot), made unique with -2, -3, ... in the queries' order."""
    names: dict[Path, str] = {}
    taken: set[str] = set()
    for image in images:
        base = image.stem.lstrip(".") or "query"
        name, n = base, 1
        while name in taken:
            n += 1
            name = f"{base}-{n}"
        taken.add(name)
        names[image] = name
    return names


def _explain(engine, image: Path, result, folder: Path) -> None:
    """The match pictures of ``result``'s hits, in ``folder``."""
    from dalf_model.image_io import load_image
    from dalf_retrieval.explain import explain_hits

    written = explain_hits(result, load_image(image), image.name, engine.stored, folder)
    console.print(f"{len(written)} match picture{'' if len(written) == 1 else 's'} -> {folder}", highlight=False)


def print_result(image: Path, result, as_json: bool, several: bool, first: bool) -> None:
    """One query's answer: a JSON line, or a text line per hit (under a header when there
    are several queries); on a collection, each hit's shard, and a warning on stderr for
    each shard that did not answer."""
    numbers = {s.directory: n for n, s in enumerate(result.shards or [], 1)}
    for status in result.missing:
        console.print(f"[yellow]warning:[/yellow] {escape(str(image))}: shard {escape(status.directory)} did not answer "
                      f"({escape(status.error or '')}); its images are not in the answer", highlight=False, soft_wrap=True)
    if as_json:
        answer = {"query": str(image), "confident": result.confident, "hits": [h.as_json() for h in result]}
        if result.shards is not None:
            answer["shards"] = [vars(s) for s in result.shards]
        typer.echo(json.dumps(answer))
        return
    if several:
        typer.echo(("" if first else "\n") + f"==> {image} <==")
    reranked = any(h.verified is not None for h in result) or not result.hits  # none: none confident (confident_only)
    if reranked and not result.confident:
        where = "in the shards that answered " if result.shards is not None else "indexed "
        typer.echo(f"no confident match: nothing {where}shares more verified matches with this image than unrelated images do"
                   + ("; the closest:" if result.hits else ""))
    if result.hits:
        typer.echo(f"{'rank':>4}  {'score':>9}" + (f"  {'verified':>8}  {'sig':>6}  {'hit':<9}" if reranked else "")
                   + ("  shard" if numbers else "") + "  path  [label]")
    for h in result:
        verified = "" if h.verified is None else (
            f"  {h.verified:>8}  {h.significance:>6.1f}  {'confident' if h.confident else 'weak':<9}"
        )
        shard = f"  {numbers[h.shard]:>5}" if numbers else ""
        typer.echo(f"{h.rank:>4}  {h.score:>9.4f}{verified}{shard}  {h.path}  [{h.label}]")


@app.command()
@cli_errors
def match(
    image_a: Path = typer.Argument(..., metavar="IMAGE_A", help="First image."),
    image_b: Path = typer.Argument(..., metavar="IMAGE_B", help="Second image."),
    out: Optional[Path] = typer.Option(None, metavar="PATH", help="Write the two images side by side with the verified matches (PNG)."),
    method: str = typer.Option("dalf", metavar="NAME", help="Local features: dalf, sift, orb or akaze."),
    precision: str = typer.Option("float32", metavar="NAME", help=PRECISION_HELP),
    mask_a: Optional[Path] = typer.Option(None, metavar="PATH", help="Mask of the first image (default: <stem>.mask.png beside it)."),
    mask_b: Optional[Path] = typer.Option(None, metavar="PATH", help="Mask of the second image (default: <stem>.mask.png beside it)."),
    border_margin: int = typer.Option(DEFAULT_BORDER_MARGIN, metavar="PX", help="Drop keypoints this many pixels from the image border, as new indexes do (0: keep them)."),
    lines: int = typer.Option(MATCH_LINES, metavar="N", help="With --out: lines drawn, evenly spread over the matches (0: all; every match is marked)."),
    weights: Optional[Path] = WEIGHTS,
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """The verified correspondences between two images, as re-ranking counts them."""
    from dalf_retrieval.methods import make_method
    from dalf_retrieval.rerank.draw import draw_matches
    from dalf_retrieval.rerank.pair import match_pair

    if lines < 0:
        raise DALFError(f"--lines must be >= 0, got {lines}")
    result = match_pair(make_method(method, precision=precision, weights=weights), image_a, image_b, mask_a, mask_b, border_margin)
    if out is not None:
        draw_matches(result.image_a, result.image_b, *result.points, out, (image_a.name, image_b.name), lines)
    summary = {"a": str(image_a), "b": str(image_b), "keypoints_a": len(result.features_a),
               "keypoints_b": len(result.features_b), "verified": len(result.pairs)}
    if out is not None:
        summary["out"] = str(out)
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        typer.echo(f"{len(result.pairs)} verified matches ({len(result.features_a)} and {len(result.features_b)} keypoints)"
                   + (f" -> {out}" if out else ""))


@app.command()
@cli_errors
def info(index_dir: Path = INDEX_DIR, as_json: bool = typer.Option(False, "--json", help="Machine-readable output: numbers as numbers.")) -> None:
    """What is in an index: images, labels, files removed, vocabulary, encoding, sizes."""
    from dalf_retrieval.engine import RetrievalEngine

    with RetrievalEngine.open(index_dir) as engine:
        summary = engine.summary()
    if as_json:
        typer.echo(json.dumps(summary))
        return
    for key, value in summary.items():
        typer.echo(f"{key:<26} {'none yet' if value is None else value}")


@app.command()
@cli_errors
def compact(
    index_dir: Path = INDEX_DIR,
    stored_features: str = typer.Option("compact", metavar="KIND", help="compact, or opq<bytes>x<keypoints>."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Store compact re-ranking data in an index that stores full features (older indexes, or 'index --stored-features full'), rewriting what it holds; queries go on meanwhile."""
    from dalf_retrieval.engine import RetrievalEngine

    start = time.perf_counter()
    with RetrievalEngine.open(index_dir, read_only=False) as engine:
        before = engine.summary()["stored_bytes"]
        bar, update = progress_bar("compacting", quiet)
        with bar:
            rewritten = engine.compact(stored_features, update)
        after = engine.summary()["stored_bytes"]
    typer.echo(f"{rewritten} images rewritten, stored features {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB "
               f"in {time.perf_counter() - start:.1f} s -> {index_dir}")


@app.command()
@cli_errors
def remove(paths: list[str] = typer.Argument(..., metavar="IMAGE", help="Image files (or their indexed keys) to forget."), index_dir: Path = INDEX_DIR) -> None:
    """Remove images from the index; other images keep their ids.

    The removal sticks: it is recorded in the index, and 'index' of their folder leaves them out until 'restore IMAGE...' or 'index --include-removed' brings them back ('list --removed' shows them)."""
    from dalf_retrieval.engine import RetrievalEngine

    with RetrievalEngine.open(index_dir, read_only=False) as engine:
        removed = engine.remove(paths)
    typer.echo(f"{len(removed)} removed (kept out of later runs of 'index'; 'restore' brings them back)")


@app.command()
@cli_errors
def restore(
    paths: list[str] = typer.Argument(..., metavar="IMAGE", help="Files removed earlier (paths, or their indexed keys) to index again."),
    index_dir: Path = INDEX_DIR,
    weights: Optional[Path] = WEIGHTS,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Undo 'remove': index the files again, and let 'index' of their folder keep them."""
    from dalf_retrieval.engine import RetrievalEngine

    bar, update = progress_bar("restoring", quiet)
    with RetrievalEngine.open(index_dir, read_only=False, weights=weights) as engine, bar:
        report = engine.restore(paths, progress=update)
    for key, reason in report.skipped.items():
        console.print(f"[yellow]skipped[/yellow] {escape(key)}: {escape(reason)}", highlight=False)
    typer.echo(f"{len(report.added)} restored, {len(report.unchanged)} unchanged, {len(report.skipped)} skipped")


@app.command("list")
@cli_errors
def list_images(
    index_dir: Path = INDEX_DIR,
    removed: bool = typer.Option(False, "--removed", help="List the files removed with 'remove' instead, which 'index' leaves out."),
    as_json: bool = typer.Option(False, "--json", help="JSON Lines: one object per image."),
) -> None:
    """What is indexed: one line per image, by id.

    Text: id, keypoints, when indexed (UTC), path in its collection and label. --json: one object per line with the absolute path and the size too. Rows are read page by page, so an index of any size lists in little memory."""
    from dalf_retrieval.engine import RetrievalEngine

    out = sys.stdout  # written to as is, buffered: millions of lines, one flush per buffer
    with RetrievalEngine.open(index_dir) as engine:
        if removed:
            lines = ((json.dumps(vars(r)) if as_json else f"{r.removed_at}  {printable(r.absolute_path)}") for r in engine.removed())
        else:
            lines = (json.dumps(vars(i)) if as_json else f"{i.id:>7}  {i.keypoints:>5}  {i.indexed_at or '-':<25}  {printable(i.path)}  [{printable(i.label)}]"
                     for i in engine.images())
        for line in lines:
            out.write(line + "\n")
    out.flush()  # here, where a reader gone away (| head) is still a quiet exit



@app.command()
@cli_errors
def check(
    index_dir: Path = INDEX_DIR,
    repair: bool = typer.Option(False, "--repair", help="Rebuild what is derived (features of unchanged files, vocabulary, histograms, vectors) and delete orphan files; a row whose file is gone is removed and named."),
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="PATH", help="DALF checkpoint to re-extract with under --repair (default: $DALF_WEIGHTS, the cache, a checked download)."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Verify an index: database integrity, stored features, vocabulary, histograms, vectors, orphan files."""
    from dalf_retrieval.engine import RetrievalEngine

    engine = RetrievalEngine.open(index_dir, read_only=not repair, weights=weights)
    try:
        findings = engine.check(repair=repair)
        after = engine.check() if repair else findings
    finally:
        engine.close()
    if as_json:
        typer.echo(json.dumps([{"check": f.check, "ok": f.ok, "detail": f.detail, "repaired": f.repaired} for f in findings]))
    else:
        for f in findings:
            status = "ok" if f.ok else ("repaired" if f.repaired else "PROBLEM")
            typer.echo(f"{f.check:<11} {status:<9} {f.detail}")
            for action in f.repaired:
                typer.echo(f"{'':<21} {action}")
    if not all(f.ok for f in after):
        raise typer.Exit(1)


@app.command()
@cli_errors
def snapshot(
    destination: Path = typer.Argument(..., metavar="DEST", help="A new directory for the copy (it must not exist)."),
    index_dir: Path = INDEX_DIR,
) -> None:
    """Copy an index as it is at one moment, safe while 'index' writes to it and 'serve' answers from it.

    The copy opens as an index, passes 'check', and answers queries as the index did at the change it shows. A snapshot cut short (Ctrl-C, a crash) leaves no DEST."""
    from dalf_retrieval.index.snapshot import take_snapshot

    start = time.perf_counter()
    with console.status(f"copying {index_dir}..."):
        taken = take_snapshot(index_dir, destination)
    tries = f", after {taken.attempts} tries (the index changed meanwhile)" if taken.attempts > 1 else ""
    typer.echo(f"{taken.images} images, change {taken.generation}, {taken.bytes / 1e6:.1f} MB in "
               f"{time.perf_counter() - start:.1f} s{tries} -> {destination}")
