"""The ``dalf-retrieve`` command line: a thin shell over the library.

Library errors become one-line messages on stderr with exit code 1, never a traceback.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import time
import traceback
from pathlib import Path
from typing import Optional

import click
import numpy as np
import typer
from rich.console import Console
from rich.markup import escape

from dalf_model import DALFError, load_dalf
from dalf_model.bench import MODES
from dalf_retrieval.methods.bounded import DEFAULT_MAX_SIDE
from dalf_retrieval.rerank import DEFAULT_SHORTLIST

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Deformable-object retrieval with DALF features.")
console = Console(stderr=True)


VERBOSE = {"on": False}  # set by --verbose, read when an unexpected error is reported


def _log_traceback(err: BaseException) -> Path | None:
    """Write the traceback of ``err`` to a new file in the cache's logs folder; its path, or
    None when even that cannot be written."""
    from dalf_model.weights import cache_dir

    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    path = cache_dir() / "logs" / f"error-{stamp}-{os.getpid()}.log"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(traceback.format_exception(type(err), err, err.__traceback__)))
    except OSError:
        return None
    return path


def cli_errors(command):
    """Turn library exceptions into a one-line error and exit code 1; anything unexpected
    into one line saying where its traceback was written (printed too with --verbose)."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except DALFError as err:
            console.print(f"[red]error:[/red] {escape(str(err))}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/yellow]")
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort, click.ClickException):
            raise
        except Exception as err:  # a bug or an unforeseen fault: never a bare traceback
            logged = _log_traceback(err)
            if VERBOSE["on"]:
                traceback.print_exception(type(err), err, err.__traceback__)
            where = f"traceback in {logged}" if logged else "the traceback could not be written"
            summary = str(err).strip().splitlines()[0] if str(err).strip() else ""
            console.print(f"[red]error:[/red] unexpected {type(err).__name__}: {escape(summary)} ({escape(where)}; --verbose prints it)",
                          highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper


@app.callback()
def main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log what the library does, and print the traceback of an unexpected error.")) -> None:
    VERBOSE["on"] = verbose
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


@app.command()
@cli_errors
def extract(
    image: Path = typer.Argument(..., help="Image file to extract features from."),
    mask: Optional[Path] = typer.Option(None, help="Object mask (non-zero = object), same size as the image."),
    top_k: int = typer.Option(1024, "--top-k", "-k", help="Most keypoints to keep."),
    out: Optional[Path] = typer.Option(None, help="Write keypoints, scores and descriptors to this .npz file."),
    fast: bool = typer.Option(False, help="bfloat16 fast mode (close to, not identical with, the reference)."),
    max_side: Optional[int] = typer.Option(None, help="Downscale images whose longer side exceeds this."),
    weights: Optional[Path] = typer.Option(None, help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary instead of text."),
) -> None:
    """Extract DALF keypoints and descriptors from one image."""
    extractor = load_dalf(weights, precision="bfloat16" if fast else "float32", max_side=max_side)
    start = time.perf_counter()
    features = extractor.extract(image, mask=mask, top_k=top_k)
    seconds = time.perf_counter() - start
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out, keypoints=features.keypoints, scores=features.scores, descriptors=features.descriptors)
    height, width = features.image_size
    summary = {"image": str(image), "width": width, "height": height, "keypoints": len(features), "seconds": round(seconds, 3)}
    if out is not None:
        summary["out"] = str(out)
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        typer.echo(f"{image}: {len(features)} keypoints in {width}x{height} ({seconds:.2f} s)" + (f" -> {out}" if out else ""))


@app.command("bench-extract")
@cli_errors
def bench_extract(
    width: int = typer.Option(640, help="Image width."),
    height: int = typer.Option(480, help="Image height."),
    repeats: int = typer.Option(5, help="Timed runs per image (the median is reported)."),
    top_k: int = typer.Option(1024, "--top-k", "-k", help="Keypoints per image."),
    threads: Optional[int] = typer.Option(None, help="Torch threads (default: all cores)."),
    modes: str = typer.Option(",".join(MODES), help="Comma-separated: literal (the unoptimised baseline), float32, bfloat16."),
    profile: bool = typer.Option(False, help="Also print a per-stage profile (time, GFLOP, GFLOP/s) of each precision."),
    weights: Optional[Path] = typer.Option(None, help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
) -> None:
    """Time extraction in each mode on bundled photographs, on this CPU (described first)."""
    from dalf_model import bench

    chosen = tuple(mode.strip() for mode in modes.split(",") if mode.strip())
    unknown = [mode for mode in chosen if mode not in MODES]
    if unknown or not chosen:
        raise DALFError(f"unknown mode {', '.join(unknown) or '(none given)'}; choose from {', '.join(MODES)}")
    with console.status("timing DALF extraction..."):
        results = bench.run(chosen, width=width, height=height, repeats=repeats, top_k=top_k, threads=threads, weights=weights)
    typer.echo(bench.format_report(results, width, height))
    if profile:
        image = bench.sample_images(width, height)[0]
        for precision in (mode for mode in chosen if mode != "literal"):
            with console.status(f"profiling {precision}..."):
                stages = bench.profile_stages(load_dalf(weights, precision=precision), image, repeats, top_k)
            typer.echo("\n" + bench.format_profile(stages, precision))


def _progress_bar(description: str, quiet: bool):
    """A rich progress bar (rate, ETA) and the callback the engine reports to."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, disable=quiet,
    )
    task = bar.add_task(description, total=None, rate="")
    start = time.perf_counter()

    def update(done: int, total: int, key: str) -> None:
        rate = done / max(time.perf_counter() - start, 1e-9)
        bar.update(task, completed=done, total=total, rate=f"{rate:.2f} img/s")

    return bar, update


@contextlib.contextmanager
def _method_bars(quiet: bool):
    """Yields ``progress_for(method)``: a new progress bar per method, all stopped on exit."""
    bars = []

    def progress_for(name: str):
        bar, update = _progress_bar(f"{name:<6}", quiet)
        bar.start()
        bars.append(bar)
        return update

    try:
        yield progress_for
    finally:
        for bar in bars:
            bar.stop()


INDEX_DIR = typer.Option(Path("index_data"), "--index-dir", help="Index directory.")


@app.command()
@cli_errors
def index(
    db_dir: Path = typer.Argument(..., help="Folder of images to index (recursively)."),
    index_dir: Path = INDEX_DIR,
    method: Optional[str] = typer.Option(None, help="Local features: dalf, sift, orb or akaze (new index: dalf)."),
    vocab_size: Optional[int] = typer.Option(None, help="Visual words in the vocabulary (new index: 2000, fewer while the collection is small)."),
    sample: Optional[int] = typer.Option(None, help="Descriptors sampled evenly over the images to train it (new index: 100000)."),
    encoding: Optional[str] = typer.Option(None, help="Histogram encoding: sqrt-tfidf, tfidf or paper (new index: sqrt-tfidf)."),
    search: Optional[str] = typer.Option(None, help="exact, compressed (IVF-PQ, for millions of images) or auto (new index: auto = compressed from 50,000 images)."),
    precision: Optional[str] = typer.Option(None, help="DALF precision: float32, bfloat16 (fast) or auto (new index: auto = whichever measured faster on this CPU)."),
    mask_margin: Optional[int] = typer.Option(None, help="Keep keypoints this many pixels inside their mask (new index: 0)."),
    max_side: Optional[int] = typer.Option(None, help="Extract from images downscaled to this longer side, keypoints in original pixels (new index: 1600; 0: full size)."),
    rebuild_vocab: bool = typer.Option(False, "--rebuild-vocab", help="Retrain the vocabulary from the stored features."),
    prune: bool = typer.Option(True, help="Forget indexed files that are no longer in DB_DIR."),
    use_ray: bool = typer.Option(False, "--ray", help='Decode and extract on a new local Ray instance, one worker per core (needs pip install "dalf-retrieval\\[ray]").'),  # the backslash: [ray] is not rich markup
    ray_address: Optional[str] = typer.Option(None, "--ray-address", metavar="ADDRESS", help="Decode and extract on the Ray cluster at ADDRESS (its head's host:port, or auto); implies --ray."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Index (or update the index of) every image under DB_DIR."""
    from dalf_retrieval.engine import RetrievalEngine

    if not db_dir.is_dir():
        raise DALFError(f"{db_dir}: not a directory")
    on_ray = use_ray or ray_address is not None
    if on_ray:
        from dalf_retrieval.distributed import import_ray, index_folder_on_ray

        import_ray()  # without the extra, fail before an index is created
    start = time.perf_counter()
    given = {"method": method, "vocab_size": vocab_size, "sample": sample, "encoding": encoding, "search": search,
             "precision": precision, "mask_margin": mask_margin, "max_side": max_side}
    engine = RetrievalEngine.open_or_create(index_dir, **{k: v for k, v in given.items() if v is not None})
    bar, update = _progress_bar("indexing", quiet)
    with bar:
        if on_ray:
            report = index_folder_on_ray(engine, db_dir, ray_address, prune=prune, progress=update)
        else:
            report = engine.index_folder(db_dir, prune=prune, progress=update)
    if rebuild_vocab:
        engine.rebuild_vocabulary()
    seconds = time.perf_counter() - start
    for key, reason in report.skipped.items():
        console.print(f"[yellow]skipped[/yellow] {escape(key)}: {escape(reason)}", highlight=False)
    typer.echo(
        f"{len(report.added)} indexed, {len(report.unchanged)} unchanged, {len(report.skipped)} skipped, "
        f"{len(report.removed)} removed in {seconds:.1f} s -> {index_dir}"
    )


@app.command()
@cli_errors
def query(
    image: Path = typer.Argument(..., help="Query image."),
    k: int = typer.Option(20, "-k", help="How many results."),
    mask: Optional[Path] = typer.Option(None, help="Object mask of the query image."),
    index_dir: Path = INDEX_DIR,
    rerank: int = typer.Option(DEFAULT_SHORTLIST, help="Re-score this many first-stage candidates by verified local matches (0: the paper's plain BoVW ranking)."),
    expand: bool = typer.Option(False, "--expand", help="Query expansion from verified results: a second search with the best verified hits added to the query (slower, finds more views)."),
    explain: Optional[Path] = typer.Option(None, help="Write a picture of the verified matches with each hit into this folder."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """The K indexed images most similar to IMAGE."""
    from dalf_retrieval.engine import RetrievalEngine

    if k <= 0:
        raise DALFError(f"-k must be positive, got {k}")
    if rerank < 0:
        raise DALFError(f"--rerank must be >= 0, got {rerank}")
    if expand and rerank == 0:
        raise DALFError("--expand needs re-ranking; drop --rerank 0")
    if not image.is_file():
        raise DALFError(f"{image}: no such file")
    engine = RetrievalEngine.open(index_dir)
    hits = engine.query(image, k=k, mask=mask, rerank=rerank, expand=expand)
    if explain is not None:
        from dalf_retrieval.rerank.pair import explain_hits

        written = explain_hits(engine, image, mask, hits, explain)
        console.print(f"{len(written)} match pictures -> {explain}", highlight=False)
    if as_json:
        typer.echo(json.dumps([
            {"rank": h.rank, "id": h.id, "score": round(h.score, 6), "verified": h.verified, "path": h.path, "label": h.label}
            for h in hits
        ]))
        return
    for h in hits:
        verified = "" if h.verified is None else f"  {h.verified:>4} matches"
        typer.echo(f"{h.rank:>3}  {h.score:>9.4f}{verified}  {h.path}  [{h.label}]")


@app.command()
@cli_errors
def match(
    image_a: Path = typer.Argument(..., help="First image."),
    image_b: Path = typer.Argument(..., help="Second image."),
    out: Optional[Path] = typer.Option(None, help="Write the two images side by side with the verified matches (PNG)."),
    method: str = typer.Option("dalf", help="Local features: dalf, dalf-fast, sift, orb or akaze."),
    mask_a: Optional[Path] = typer.Option(None, help="Mask of the first image (default: <stem>.mask.png beside it)."),
    mask_b: Optional[Path] = typer.Option(None, help="Mask of the second image (default: <stem>.mask.png beside it)."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """The verified correspondences between two images, as re-ranking counts them."""
    from dalf_retrieval.methods import make_method
    from dalf_retrieval.rerank.draw import draw_matches
    from dalf_retrieval.rerank.pair import match_pair

    result = match_pair(make_method(method), image_a, image_b, mask_a, mask_b)
    if out is not None:
        draw_matches(result.image_a, result.image_b, *result.points, out)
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
def info(index_dir: Path = INDEX_DIR, as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """What is in an index: images, labels, vocabulary, encoding, sizes."""
    from dalf_retrieval.engine import RetrievalEngine

    summary = RetrievalEngine.open(index_dir).summary()
    if as_json:
        typer.echo(json.dumps(summary))
        return
    for key, value in summary.items():
        typer.echo(f"{key:<26} {value}")


@app.command()
@cli_errors
def remove(paths: list[str] = typer.Argument(..., help="Image files (or their indexed keys) to forget."), index_dir: Path = INDEX_DIR) -> None:
    """Remove images from the index; other images keep their ids."""
    from dalf_retrieval.engine import RetrievalEngine

    removed = RetrievalEngine.open(index_dir, read_only=False).remove(paths)
    typer.echo(f"{len(removed)} removed")


@app.command("bench-retrieval")
@cli_errors
def bench_retrieval(
    images: Optional[list[int]] = typer.Option(None, "--images", help="Measure the engine at this many synthetic images (repeatable, e.g. --images 100000 --images 1000000): build, +1%, -100, latency, recall, memory, disk."),
    as_json: bool = typer.Option(False, "--json", help="With --images: one JSON object per size, one per line."),
    indexing: bool = typer.Option(True, help="Time indexing and queries on generated 640x480 images."),
    rerank_images: int = typer.Option(10_000, help="Images in the index the re-ranked vs plain query is timed on (0: skip)."),
    workdir: Optional[Path] = typer.Option(None, help="Folder for the temporary indexes (default: the system's temporary folder)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress output."),
) -> None:
    """Time indexing and queries with and without re-ranking; with --images, the engine at scale."""
    if images:
        from dalf_retrieval.benchmark import scale as bench_scale

        if min(images) < 1000:
            raise DALFError(f"--images must be at least 1000, got {min(images)}")
        figures = []
        for size in images:
            with console.status(f"{size:,} images...") as status:
                report = (lambda message: None) if quiet else (lambda message: status.update(f"{size:,} images: {message}"))
                figures.append(bench_scale.bench_scale(size, report, workdir))
            if as_json:
                typer.echo(bench_scale.as_json(figures[-1]))
        if not as_json:
            typer.echo(bench_scale.format_scale(figures))
        return
    if as_json:
        raise DALFError("--json goes with --images")
    from dalf_retrieval.benchmark import speed as bench

    if rerank_images < 0:
        raise DALFError(f"--rerank-images must be >= 0, got {rerank_images}")
    with console.status("timing indexing and queries..."):
        figures = bench.bench_indexing() if indexing else None
    scale = None
    if rerank_images:
        bar, update = _progress_bar(f"index of {rerank_images}", quiet)
        with bar:
            scale = bench.bench_rerank_at_scale(rerank_images, progress=update)
    typer.echo(bench.format_report(figures, scale))


DEFAULT_REAL = Path("../shared/data/real")


def _real_folder(real: Optional[Path], use_real: bool) -> Optional[Path]:
    """The folder of real sequences: the option, else ../shared/data/real when present."""
    if not use_real:
        return None
    if real is not None:
        if not real.is_dir():
            raise DALFError(f"{real}: not a directory")
        return real
    return DEFAULT_REAL if DEFAULT_REAL.is_dir() else None


@app.command("make-dataset")
@cli_errors
def make_dataset(
    out: Path = typer.Argument(..., help="Folder to write the dataset into."),
    objects: int = typer.Option(40, help="Objects (folders with several views)."),
    views: int = typer.Option(8, help="Views per object, from mild to strong deformation."),
    distractors: int = typer.Option(20, help="Single-image distractor folders."),
    seed: int = typer.Option(0, help="Random seed: the same seed gives the same dataset."),
    width: int = typer.Option(400, help="Image width."),
    height: int = typer.Option(300, help="Image height."),
    real: Optional[Path] = typer.Option(None, help="Folder with deform_bag.mp4 / kanagawa_*.png (default: ../shared/data/real if present)."),
    use_real: bool = typer.Option(True, "--real-objects/--no-real-objects", help="Add the real sequences as extra objects."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Write a deformable-object dataset rendered from bundled photographs."""
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset as generate

    if out.exists() and any(out.iterdir()):
        raise DALFError(f"{out}: exists and is not empty; choose a new folder")
    spec = DatasetSpec(objects, views, distractors, (width, height), seed)
    bar, update = _progress_bar("rendering", quiet)
    with bar:
        try:
            counts = generate(out, spec, _real_folder(real, use_real), update)
        except ValueError as err:
            raise DALFError(str(err)) from None
    typer.echo(
        f"{counts['images']} images: {counts['objects']} objects ({counts['real_objects']} real), "
        f"{counts['distractors']} distractors -> {out}"
    )


@app.command()
@cli_errors
def check(
    index_dir: Path = INDEX_DIR,
    repair: bool = typer.Option(False, "--repair", help="Rebuild what is derived (features of unchanged files, vocabulary, histograms, vectors) and delete orphan files; a row whose file is gone is removed and named."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Verify an index: database integrity, stored features, vocabulary, histograms, vectors, orphan files."""
    from dalf_retrieval.check import check_index
    from dalf_retrieval.engine import RetrievalEngine

    engine = RetrievalEngine.open(index_dir, read_only=not repair)
    try:
        findings = check_index(engine, repair=repair)
        after = check_index(engine) if repair else findings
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
def benchmark(
    dataset: Path = typer.Argument(..., help="Dataset folder (one folder per object; see README)."),
    methods: str = typer.Option("dalf,sift,orb", help="Comma-separated: dalf, sift, orb, akaze."),
    out: Path = typer.Option(Path("benchmark_results"), help="Folder for results.json/.md and the plots."),
    vocab_size: Optional[int] = typer.Option(None, help="Visual words per method (default: the engine's, 2000; paper protocol: 300)."),
    sample: Optional[int] = typer.Option(None, help="Descriptors sampled evenly over the database images (default: the engine's, 100000; paper protocol: 10000)."),
    top_k: int = typer.Option(1024, "--top-k", help="Keypoints per image."),
    seed: int = typer.Option(0, help="Sampling and K-Means seed."),
    cache: bool = typer.Option(True, help="Reuse features extracted by an earlier run on the same files."),
    mask_margin: int = typer.Option(0, help="Keep keypoints this many pixels inside the masks (0: the paper's protocol)."),
    max_side: int = typer.Option(DEFAULT_MAX_SIDE, help="Extract from images downscaled to this longer side, as indexes do (0: full size)."),
    rerank: int = typer.Option(DEFAULT_SHORTLIST, help="Re-score this many first-stage candidates per query, as 'query' does."),
    protocol: str = typer.Option("engine", help="engine (the engine's query path with its defaults) or paper (300 words, 10,000 samples, no re-ranking)."),
    query_masks: str = typer.Option("use", help="use: queries inside their masks; none: whole query photos against the masked database."),
    expand: bool = typer.Option(False, "--expand", help="Query with expansion from verified results, as 'query --expand' does."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Accuracy@K and AUC of each method on DATASET, through the engine's query path."""
    from dalf_retrieval.benchmark import PAPER_SAMPLE, PAPER_VOCABULARY, run_benchmark

    if protocol not in ("engine", "paper"):
        raise DALFError(f"unknown protocol {protocol!r}; choose engine or paper")
    if protocol == "paper":
        vocab_size, sample, rerank = PAPER_VOCABULARY, PAPER_SAMPLE, 0
        if expand:
            raise DALFError("--expand needs re-ranking, which the paper's protocol does not have")
    if query_masks not in ("use", "none"):
        raise DALFError(f"unknown --query-masks {query_masks!r}; choose use or none")
    names = [m.strip() for m in methods.split(",") if m.strip()]
    start = time.perf_counter()
    with _method_bars(quiet) as progress_for:
        results, paths = run_benchmark(
            dataset, names, out, vocab_size, sample, top_k, seed, cache, progress_for, mask_margin, rerank,
            query_masks == "use", expand, max_side,
        )
    typer.echo(paths["results.md"].read_text())
    for r in results:
        source = "cached features" if r.cached else "extracted now"
        typer.echo(f"{r.name}: {r.seconds_per_image:.3f} s per image ({source})")
    typer.echo(f"total {time.perf_counter() - start:.1f} s; pictures: {paths['accuracy_at_k.png']}, {paths['retrievals.png']}")


@app.command()
@cli_errors
def demo(
    folder: Path = typer.Option(Path("dalf_demo"), "--dir", help="Where the demo writes its dataset, index and results."),
    objects: int = typer.Option(8, help="Objects in the demo dataset."),
    views: int = typer.Option(4, help="Views per object."),
    real: Optional[Path] = typer.Option(None, help="Folder with the real sequences (default: ../shared/data/real if present)."),
) -> None:
    """Make a small dataset, index it, run a few queries and the DALF vs SIFT benchmark."""
    import shutil

    from dalf_retrieval.benchmark import PAPER_SAMPLE, PAPER_VOCABULARY, run_benchmark
    from dalf_retrieval.benchmark.dataset import load_dataset
    from dalf_retrieval.engine import IndexConfig, RetrievalEngine
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset as generate

    start = time.perf_counter()
    data, index_dir, results_dir = folder / "dataset", folder / "index", folder / "benchmark"
    for old in (data, index_dir):
        shutil.rmtree(old, ignore_errors=True)
    typer.echo(f"1/4 rendering a dataset of {objects} deformable objects x {views} views -> {data}")
    generate(data, DatasetSpec(objects, views, max(2, objects // 2), (320, 240), 0), _real_folder(real, True))
    parsed = load_dataset(data)
    typer.echo(f"2/4 indexing the {len(parsed.database)} database images (queries left out) -> {index_dir}")
    engine = RetrievalEngine.create(index_dir, IndexConfig())
    bar, update = _progress_bar("indexing", False)
    with bar:
        engine.add([parsed.entries[k].path for k in parsed.database], root=data, progress=update)
    typer.echo("3/4 querying with views the index has never seen")
    for query in parsed.queries[:3]:
        hits = engine.query(parsed.entries[query].path, k=3, mask=parsed.entries[query].mask)
        marks = ", ".join(f"{h.path} {'✓' if h.label == parsed.labels[query] else '✗'} ({h.score:.2f})" for h in hits)
        typer.echo(f"    {query}: {marks}")
    typer.echo("4/4 benchmark, DALF vs SIFT")
    with _method_bars(quiet=False) as progress_for:
        results, paths = run_benchmark(data, ["dalf", "sift"], results_dir, progress_for=progress_for)
    typer.echo(paths["results.md"].read_text())
    typer.echo(f"done in {time.perf_counter() - start:.0f} s. Pictures: {paths['accuracy_at_k.png']} and {paths['retrievals.png']}")

