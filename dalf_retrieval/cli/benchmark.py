"""The benchmark's commands: bench-retrieval, bench-defaults, make-dataset, benchmark, demo."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from dalf_model import DALFError
from dalf_retrieval.benchmark.config import BenchmarkConfig
from dalf_retrieval.config import DEFAULT_BORDER_MARGIN, DEFAULT_LINK_CANDIDATES, DEFAULT_MAX_SIDE, DEFAULT_SHORTLIST

from .app import PRECISION_HELP, WEIGHTS, app, cli_errors, console, method_bars, progress_bar

SHARED_REAL = Path("../shared/data/real")  # where a checkout of this project keeps the real sequences: the default of --real


@app.command("bench-retrieval")
@cli_errors
def bench_retrieval(
    images: Optional[list[int]] = typer.Option(None, "--images", metavar="N", help="Measure the engine at this many synthetic images (repeatable, e.g. --images 100000 --images 1000000): build, +1%, -100, latency, recall, memory, disk."),
    as_json: bool = typer.Option(False, "--json", help="With --images: one JSON object per size, one per line."),
    rerank: bool = typer.Option(False, "--rerank", help="With --images: the accurate mode too, re-ranking data stored for every image and queries re-ranking 100 candidates."),
    indexing: bool = typer.Option(True, help="Time indexing and queries on generated 640x480 images."),
    rerank_images: int = typer.Option(10_000, metavar="N", help="Images in the index the re-ranked vs plain query is timed on (0: skip)."),
    workdir: Optional[Path] = typer.Option(None, metavar="DIR", help="Folder for the temporary indexes (default: the system's temporary folder)."),
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, the cache, a checked download); --images loads no model."),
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
                figures.append(bench_scale.bench_scale(size, report, workdir, rerank=rerank))
            if as_json:
                typer.echo(bench_scale.as_json(figures[-1]))
        if not as_json:
            typer.echo(bench_scale.format_scale(figures))
        return
    if as_json or rerank:
        raise DALFError(f"{'--json' if as_json else '--rerank'} goes with --images")
    from dalf_retrieval.benchmark import speed as bench

    if rerank_images < 0:
        raise DALFError(f"--rerank-images must be >= 0, got {rerank_images}")
    with console.status("timing indexing and queries..."):
        figures = bench.bench_indexing(weights=weights) if indexing else None
    scale = None
    if rerank_images:
        bar, update = progress_bar(f"index of {rerank_images}", quiet)
        with bar:
            scale = bench.bench_rerank_at_scale(rerank_images, progress=update, weights=weights)
    typer.echo(bench.format_report(figures, scale))


@app.command("bench-defaults")
@cli_errors
def bench_defaults(
    dataset: Path = typer.Argument(..., metavar="DATASET", help="Dataset folder (e.g. from 'make-dataset --preset hard')."),
    images: int = typer.Option(100, metavar="N", help="Database images to index: the timed queries' other views first."),
    queries: int = typer.Option(12, metavar="N", help="Whole query photos to time."),
    weights: Optional[Path] = WEIGHTS,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Indexing time and warm query latency of today's defaults against the previous ones, side by side in one run."""
    from dalf_retrieval.benchmark.defaults import bench_defaults as measure, format_report

    if images < 2 or queries < 1:
        raise DALFError("--images must be at least 2 and --queries at least 1")
    bar, update = progress_bar("measuring", quiet)
    with bar:
        sides = measure(dataset, images, queries, weights, update)
    typer.echo(format_report(sides))


@app.command("make-dataset")
@cli_errors
def make_dataset(
    out: Path = typer.Argument(..., metavar="DIR", help="Folder to write the dataset into."),
    objects: int = typer.Option(40, metavar="N", help="Objects (folders with several views)."),
    views: int = typer.Option(8, metavar="N", help="Views per object, from mild to strong deformation."),
    distractors: int = typer.Option(20, metavar="N", help="Single-image distractor folders."),
    seed: int = typer.Option(0, metavar="N", help="Random seed: the same seed gives the same dataset."),
    width: Optional[int] = typer.Option(None, metavar="PX", help="Image width (default: 400, 640 for the hard preset)."),
    height: Optional[int] = typer.Option(None, metavar="PX", help="Image height (default: 300, 480 for the hard preset)."),
    preset: str = typer.Option("default", metavar="NAME", help="default (one sheet filling the frame, deformation from mild to strong) or hard (small sheets in cluttered real scenes, strong tilt and scale, folds, occlusion, blur, dim light)."),
    real: Optional[Path] = typer.Option(None, metavar="DIR", help="Folder with deform_bag.mp4 / kanagawa_*.png (default: ../shared/data/real if present)."),
    use_real: bool = typer.Option(True, "--real-objects/--no-real-objects", help="Add the real sequences as extra objects."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Write a deformable-object dataset rendered from bundled photographs."""
    from dalf_retrieval.benchmark.synth import HARD_SIZE, PRESETS, DatasetSpec, make_dataset as generate, real_folder

    if preset not in PRESETS:
        raise DALFError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if out.exists() and any(out.iterdir()):
        raise DALFError(f"{out}: exists and is not empty; choose a new folder")
    default_size = HARD_SIZE if preset == "hard" else DatasetSpec.size
    spec = DatasetSpec(objects, views, distractors, (width or default_size[0], height or default_size[1]), seed, preset)
    bar, update = progress_bar("rendering", quiet)
    with bar:
        try:
            counts = generate(out, spec, real_folder(real, SHARED_REAL, use_real), update)
        except ValueError as err:
            raise DALFError(str(err)) from None
    typer.echo(
        f"{counts['images']} images: {counts['objects']} objects ({counts['real_objects']} real), "
        f"{counts['distractors']} distractors -> {out}"
    )


@app.command()
@cli_errors
def benchmark(
    dataset: Path = typer.Argument(..., metavar="DATASET", help="Dataset folder (one folder per object; see docs/benchmark.md)."),
    methods: str = typer.Option("dalf,sift,orb", metavar="NAME,...", help="Comma-separated feature methods: dalf, sift, orb, akaze."),
    precision: str = typer.Option(BenchmarkConfig.precision, metavar="NAME", help=PRECISION_HELP + " The DALF rows are named with it unless float32."),
    out: Path = typer.Option(Path("benchmark_results"), metavar="DIR", help="Folder for results.json/.md and the plots."),
    vocab_size: Optional[int] = typer.Option(None, metavar="N", help="Visual words per method (default: the engine's, 2000; paper protocol: 300)."),
    sample: Optional[int] = typer.Option(None, metavar="N", help="Descriptors sampled evenly over the database images (default: the engine's, 100000; paper protocol: 10000)."),
    top_k: int = typer.Option(BenchmarkConfig.top_k, "--top-k", metavar="N", help="Keypoints per image."),
    seed: int = typer.Option(0, metavar="N", help="Sampling and K-Means seed."),
    cache: bool = typer.Option(True, help="Reuse features extracted by an earlier run on the same files."),
    mask_margin: int = typer.Option(0, metavar="PX", help="Keep keypoints this many pixels inside the masks (0: the paper's protocol)."),
    max_side: int = typer.Option(DEFAULT_MAX_SIDE, metavar="PX", help="Extract from images downscaled to this longer side, as indexes do (0: full size)."),
    border_margin: int = typer.Option(DEFAULT_BORDER_MARGIN, metavar="PX", help="Drop keypoints this many pixels from the image border, as indexes do (0: keep them)."),
    rerank: int = typer.Option(DEFAULT_SHORTLIST, metavar="N", help="Re-score this many first-stage candidates per query, as 'query' does."),
    protocol: str = typer.Option("engine", metavar="NAME", help="engine (the engine's query path with its defaults) or paper (300 words, 10,000 samples, no re-ranking)."),
    query_masks: str = typer.Option("use", metavar="use|none", help="use: queries inside their masks; none: whole query photos against the masked database."),
    expand: bool = typer.Option(False, "--expand", help="Query with expansion from verified results, as 'query --expand' does."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Second pass of each query (a masked one on its mask box enlarged; a whole photo on the region of the confident best hit's matches, else the photo enlarged), as 'query' does."),
    regions: bool = typer.Option(True, "--regions/--no-regions", help="Whole-photo queries shortlisted by the vectors of their regions too, as 'query' does."),
    encodings: str = typer.Option("paper,tfidf,sqrt-tfidf", metavar="NAME,...", help="Histogram encodings to report, a row each per method (the engine's is sqrt-tfidf)."),
    query_keypoints: Optional[int] = typer.Option(None, metavar="N", help="Keypoints extracted per query (default: --top-k, as 'query' does)."),
    links: int = typer.Option(DEFAULT_LINK_CANDIDATES, metavar="N", help="Candidates verified per database image to link it to its views, as new indexes do (0: no links)."),
    stored_features: str = typer.Option(",".join(BenchmarkConfig.stored_features), metavar="KIND,...", help="What the index stores for re-ranking: compact, full or opq<bytes>x<keypoints>; several (e.g. full,compact): rows side by side, queried with the same features."),
    distractors: str = typer.Option("0", metavar="N,...", help="Generated distractors of the dataset's kind added to the database (drawn once into the cache); several (e.g. 0,1000,10000): rows side by side."),
    weights: Optional[Path] = WEIGHTS,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Accuracy@K and AUC of each method on DATASET, through the engine's query path."""
    from dalf_retrieval.benchmark import protocol as named, run_benchmark

    if query_masks not in ("use", "none"):
        raise DALFError(f"unknown --query-masks {query_masks!r}; choose use or none")
    config = named(protocol, BenchmarkConfig(
        vocab_size=vocab_size, sample=sample, top_k=top_k, precision=precision, seed=seed, mask_margin=mask_margin,
        max_side=max_side, border_margin=border_margin, rerank=rerank, query_masks=query_masks == "use", expand=expand,
        refine=refine, regions=regions, query_keypoints=query_keypoints, links=links,
        encodings=tuple(e.strip() for e in encodings.split(",") if e.strip()),
        stored_features=tuple(e.strip() for e in stored_features.split(",") if e.strip()),
        distractors=distractor_counts(distractors),
    ))
    names = [m.strip() for m in methods.split(",") if m.strip()]
    start = time.perf_counter()
    with method_bars(quiet) as progress_for:
        results, paths = run_benchmark(dataset, names, out, config, cache, progress_for, weights)
    typer.echo(paths["results.md"].read_text())
    for r in results:
        source = "cached features" if r.cached else "extracted now"
        typer.echo(f"{r.name}: {r.seconds_per_image:.3f} s per image ({source})")
    typer.echo(f"total {time.perf_counter() - start:.1f} s; pictures: {paths['accuracy_at_k.png']}, {paths['retrievals.png']}")


def distractor_counts(given: str) -> tuple[int, ...]:
    """``--distractors 0,1000,10000`` as counts; one line for anything else."""
    try:
        return tuple(int(n.strip().replace("_", "")) for n in given.split(",") if n.strip())
    except ValueError:
        raise DALFError(f"--distractors takes counts separated by commas (e.g. 0,1000), got {given!r}") from None


@app.command()
@cli_errors
def demo(
    folder: Path = typer.Option(Path("dalf_demo"), "--dir", metavar="DIR", help="Where the demo writes its dataset, index and results."),
    objects: int = typer.Option(8, metavar="N", help="Objects in the demo dataset."),
    views: int = typer.Option(4, metavar="N", help="Views per object."),
    real: Optional[Path] = typer.Option(None, metavar="DIR", help="Folder with the real sequences (default: ../shared/data/real if present)."),
    weights: Optional[Path] = WEIGHTS,
) -> None:
    """Make a small dataset of hard views (small deformed sheets in cluttered scenes, as users' photos are), index it, run a few queries and the DALF vs SIFT benchmark."""
    from dalf_retrieval.benchmark.demo import run_demo
    from dalf_retrieval.benchmark.synth import real_folder

    start = time.perf_counter()
    with method_bars(quiet=False) as progress_for:
        results, paths = run_demo(folder, objects, views, real_folder(real, SHARED_REAL), weights, typer.echo, lambda: progress_bar("indexing", False), progress_for)
    typer.echo(paths["results.md"].read_text())
    typer.echo(f"done in {time.perf_counter() - start:.0f} s. Pictures: {paths['accuracy_at_k.png']} and {paths['retrievals.png']}")
