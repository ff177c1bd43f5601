"""The ``dalf-retrieve`` command line: a thin shell over the library.

Library errors become one-line messages on stderr with exit code 1, never a traceback.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Optional

import click
import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from dalf_model import DALFError, ImageError, MaskError, load_dalf
from dalf_model.bench import MODES
from dalf_retrieval.errors import NoFeaturesError
from dalf_retrieval.methods.bounded import DEFAULT_BORDER_MARGIN, DEFAULT_MAX_SIDE
from dalf_retrieval.rerank import DEFAULT_SHORTLIST
from dalf_retrieval.rerank.draw import MAX_LINES
from dalf_retrieval.rerank.links import DEFAULT_LINK_CANDIDATES

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Deformable-object retrieval with DALF features.")
console = Console(stderr=True)


VERBOSE = {"on": False}  # set by --verbose, read when an unexpected error is reported
INDEX_DIR = typer.Option(Path("index_data"), "--index-dir", metavar="DIR", help="Index directory.")
WEIGHTS = typer.Option(None, "--weights", metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, the cache, a checked download).")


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
    into one line saying where its traceback was written (printed too with --verbose); a
    closed output pipe into a quiet exit."""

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
        except BrokenPipeError:  # the reader went away (| head): stop quietly, as other tools do
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
            raise typer.Exit(1) from None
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
    image: Path = typer.Argument(..., metavar="IMAGE", help="Image file to extract features from."),
    mask: Optional[Path] = typer.Option(None, metavar="PATH", help="Object mask (non-zero = object), same size as the image."),
    top_k: int = typer.Option(1024, "--top-k", "-k", metavar="N", help="Most keypoints to keep."),
    out: Optional[Path] = typer.Option(None, metavar="PATH", help="Write keypoints, scores and descriptors to this .npz file."),
    fast: bool = typer.Option(False, help="bfloat16 fast mode (close to, not identical with, the reference)."),
    max_side: Optional[int] = typer.Option(None, metavar="PX", help="Downscale images whose longer side exceeds this."),
    weights: Optional[Path] = WEIGHTS,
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


@app.command()
@cli_errors
def validate(
    images_dir: Path = typer.Argument(..., metavar="IMAGES_DIR", help="Photos to make the validation pairs from (recursively)."),
    pairs: int = typer.Option(16, metavar="N", help="Synthetic pairs, at the hardest difficulty, the same on every run."),
    size: int = typer.Option(256, metavar="PX", help="Side of the square crops the pairs are made of."),
    fast: bool = typer.Option(False, help="bfloat16 fast mode (close to, not identical with, the reference)."),
    weights: Optional[Path] = WEIGHTS,
    against: Optional[str] = typer.Option(None, metavar="PATH", help="Also run this checkpoint ('released': the released weights) on the same pairs and print the change, pair by pair."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON object instead of text."),
) -> None:
    """Matching score and mean matching accuracy at 3 px of a DALF checkpoint on fixed synthetic pairs
    (photometric change, homography, thin-plate-spline warp) of IMAGES_DIR: the figure that tells whether training helps."""
    from dalf_model.train.validation import evaluate, paired_change, validation_pairs

    precision = "bfloat16" if fast else "float32"
    extractor = load_dalf(weights, precision=precision)
    start = time.perf_counter()
    chosen = validation_pairs(images_dir, pairs, (size, size))
    figures = evaluate(extractor.extract, chosen)
    seconds = time.perf_counter() - start
    other = None
    if against is not None:
        other = evaluate(load_dalf(None if against == "released" else Path(against), precision=precision).extract, chosen).as_dict()
    if as_json:
        summary = {"matching_score": round(figures.matching_score, 4), "mean_matching_accuracy": round(figures.mean_matching_accuracy, 4),
                   "pairs": figures.pairs, "matches": figures.matches, "seconds": round(seconds, 2)}
        if other is not None:
            summary["against"] = {"weights": against, "matching_score": round(other["matching_score"], 4),
                                  "mean_matching_accuracy": round(other["mean_matching_accuracy"], 4)}
            for key, per_pair in (("matching_score", "scores"), ("mean_matching_accuracy", "accuracies")):
                change, error = paired_change(other[per_pair], figures.as_dict()[per_pair])
                summary["against"][f"{key}_change"] = {"mean": round(change, 4), "standard_error": round(error, 4)}
        typer.echo(json.dumps(summary))
    else:
        typer.echo(f"{figures} over {figures.pairs} pairs of {size} x {size} ({figures.matches} matches, {seconds:.1f} s)")
        if other is not None:
            typer.echo(f"against {against}: " + _figures_change(other, figures.as_dict()))


@app.command()
@cli_errors
def train(
    images_dir: Path = typer.Argument(..., metavar="IMAGES_DIR", help="Photos to train on (recursively); no labels needed."),
    out: Path = typer.Option(..., "--out", metavar="PATH", help="Checkpoint file, saved periodically and at the end; loads with --weights."),
    init: str = typer.Option("released", metavar="FROM", help="released: fine-tune the released weights (or --weights); scratch: random weights."),
    stage: str = typer.Option("both", metavar="STAGE", help="1: the backbone; 2: heat-map decoder, warper, polar HardNet, fusion; both: 1 for the first half of the steps, then 2."),
    steps: int = typer.Option(1000, metavar="N", help="Training steps."),
    batch: int = typer.Option(4, metavar="B", help="Synthetic pairs per step."),
    size: int = typer.Option(256, metavar="PX", help="Side of the square training and validation crops."),
    lr: Optional[float] = typer.Option(None, metavar="X", help="Adam learning rate (default: 1e-5 from released weights, 1e-4 from scratch)."),
    freeze_batchnorm: Optional[bool] = typer.Option(None, "--freeze-batchnorm/--update-batchnorm", help="Keep the BatchNorm statistics as loaded (default when fine-tuning), or update them (default from scratch)."),
    device: str = typer.Option("auto", metavar="DEVICE", help="auto (the GPU when there is one), cpu or cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run saved in --out, with the settings it started with."),
    checkpoint_every: int = typer.Option(100, metavar="N", help="Save the checkpoint every N steps (0: at the end only)."),
    validate_every: int = typer.Option(100, metavar="N", help="Print the validation figure every N steps (0: before and after only)."),
    validation_pairs: int = typer.Option(16, metavar="N", help="Fixed synthetic validation pairs."),
    validation_dir: Optional[Path] = typer.Option(None, metavar="DIR", help="Photos for the validation pairs (default: IMAGES_DIR)."),
    workers: int = typer.Option(0, metavar="N", help="Processes making pairs ahead of training (0: in the training loop)."),
    seed: int = typer.Option(0, metavar="N", help="Seed of the pairs, keypoint draws and dropout."),
    weights: Optional[Path] = WEIGHTS,
) -> None:
    """Train or fine-tune DALF on synthetic deformations of IMAGES_DIR (photometric change, homography, thin-plate spline):
    REINFORCE for the detector, the hard-negative ranking loss for the descriptors, in two stages.

    The progress bar shows the loss terms; the validation figure (MS and MMA at 3 px, as 'validate' prints) comes
    before, every --validate-every steps and after. Ctrl-C stops after the current step and saves; --resume goes on."""
    from dalf_model.train.trainer import Trainer, TrainingConfig

    options = {"device": device, "validation_images": validation_dir, "workers": workers}
    if resume:
        trainer = Trainer.resume(images_dir, out, **options)
    else:
        if out.exists():
            raise DALFError(f"{out}: already exists; --resume continues that run, or choose another --out")
        config = TrainingConfig(steps=steps, batch=batch, size=size, stages=stage, init=init, learning_rate=lr, freeze_batchnorm=freeze_batchnorm, seed=seed,
                                checkpoint_every=checkpoint_every, validate_every=validate_every, validation_pairs=validation_pairs)
        trainer = Trainer.start(images_dir, out, config, weights=weights, **options)
    config = trainer.config
    if trainer.done:
        typer.echo(f"{out}: all {config.steps} steps of this run are done; " + _validation_change(trainer.state.history[0], trainer.state.history[-1]))
        return
    console.print(f"training on {trainer.device.type}: {config.steps} steps of {config.batch} pairs of {config.size} x {config.size}, "
                  f"stage {config.stages}, from {config.init}, lr {config.lr:g}, BatchNorm statistics {'frozen' if config.frozen_batchnorm else 'updated'}" + (f", resuming at step {trainer.state.step}" if resume else ""),
                  highlight=False, soft_wrap=True)
    bar = Progress(TextColumn("stage {task.fields[stage]}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[losses]}"),
                   TimeElapsedColumn(), TimeRemainingColumn(), console=console)
    task = bar.add_task("train", total=config.steps, completed=trainer.state.step, stage=config.stage_at(trainer.state.step), losses="")

    def show_step(report) -> None:
        terms = report.losses
        bar.update(task, completed=report.step, stage=report.stage,
                   losses=f"L_k {terms.keypoint:+.4f}  L_p {terms.penalty:+.5f}  L_d {terms.descriptor:.3f}  reward {terms.reward:.2f}  {terms.keypoints:.0f} kp/image  {report.seconds:.1f} s/step")

    def show_validation(step: int, figures) -> None:
        bar.console.print(f"step {step}: {figures} ({figures.matches} matches on {figures.pairs} validation pairs)", highlight=False, soft_wrap=True)

    stop = _StopRequest()
    with bar, stop.installed():
        result = trainer.run(show_step, show_validation, stop.requested)
    timing = ", ".join(f"stage {stage} {result.median_step_seconds(stage):.2f}" for stage in sorted(result.step_seconds))
    typer.echo(f"{result.steps_done}/{result.total_steps} steps" + (f", median s/step on {trainer.device.type}: {timing}" if timing else "")
               + f"; checkpoint {result.checkpoint}")
    typer.echo(_validation_change(result.history[0], result.history[-1]))
    if result.stopped:
        console.print(f"[yellow]stopped[/yellow] at step {result.steps_done}; the checkpoint is saved, --resume goes on", soft_wrap=True)
        raise typer.Exit(130)


def _figures_change(before: dict, after: dict) -> str:
    """Two validation figures (``MatchingFigures.as_dict``) of the same pairs, with the mean
    change pair by pair and its standard error."""
    from dalf_model.train.validation import paired_change

    parts = []
    for name, key, per_pair in (("MS", "matching_score", "scores"), ("MMA@3px", "mean_matching_accuracy", "accuracies")):
        change, error = paired_change(before[per_pair], after[per_pair])
        spread = f" +- {error:.3f} over the pairs" if np.isfinite(error) else ", one pair: no error estimate"
        parts.append(f"{name} {before[key]:.3f} -> {after[key]:.3f} ({change:+.3f}{spread})")
    return ", ".join(parts)


def _validation_change(first: dict, last: dict) -> str:
    """The validation figures at the first and last recorded steps of a run."""
    if first["step"] == last["step"]:
        return f"validation, step {last['step']}: MS {last['matching_score']:.3f}, MMA@3px {last['mean_matching_accuracy']:.3f}"
    return f"validation, step {first['step']} -> {last['step']}: " + _figures_change(first, last)


class _StopRequest:
    """The first Ctrl-C asks a long job to stop at its next safe point; a second one
    interrupts at once."""

    def __init__(self) -> None:
        self._asked = False

    def requested(self) -> bool:
        return self._asked

    @contextlib.contextmanager
    def installed(self):
        def ask(signum, frame) -> None:
            self._asked = True
            signal.signal(signal.SIGINT, previous)
            console.print("[yellow]stopping after this step[/yellow] (Ctrl-C again to abort at once)")

        previous = signal.signal(signal.SIGINT, ask)
        try:
            yield self
        finally:
            signal.signal(signal.SIGINT, previous)


@app.command("bench-extract")
@cli_errors
def bench_extract(
    width: int = typer.Option(640, metavar="PX", help="Image width."),
    height: int = typer.Option(480, metavar="PX", help="Image height."),
    repeats: int = typer.Option(5, metavar="N", help="Timed runs per image (the median is reported)."),
    top_k: int = typer.Option(1024, "--top-k", "-k", metavar="N", help="Keypoints per image."),
    threads: Optional[int] = typer.Option(None, metavar="N", help="Torch threads (default: all cores)."),
    modes: str = typer.Option(",".join(MODES), metavar="MODE,...", help="Comma-separated: literal (the unoptimised baseline), float32, bfloat16."),
    profile: bool = typer.Option(False, help="Also print a per-stage profile (time, GFLOP, GFLOP/s) of each precision."),
    weights: Optional[Path] = WEIGHTS,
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


class _DeferredProgress(Progress):
    """A progress bar shown from its first update, so that a command failing before any
    work prints its error alone, without an empty bar."""

    def start(self) -> None:  # entering the context shows nothing yet
        pass

    def stop(self) -> None:
        if self.live.is_started:  # else rich would still print an empty line
            super().stop()

    def update(self, *args, **kwargs) -> None:
        super().start()  # does nothing once started
        super().update(*args, **kwargs)


def _progress_bar(description: str, quiet: bool):
    """A rich progress bar (rate, ETA) and the callback the engine reports to."""
    bar = _DeferredProgress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, disable=quiet,
        redirect_stdout=sys.stdout.isatty(),  # output to a file or pipe goes there, not above the bar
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
        bars.append(bar)
        return update

    try:
        yield progress_for
    finally:
        for bar in bars:
            bar.stop()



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
    precision: Optional[str] = typer.Option(None, metavar="NAME", help="DALF precision: float32, bfloat16 (fast) or auto (new index: auto = whichever measured faster on this CPU)."),
    mask_margin: Optional[int] = typer.Option(None, metavar="PX", help="Keep keypoints this many pixels inside their mask (new index: 0)."),
    max_side: Optional[int] = typer.Option(None, metavar="PX", help="Extract from images downscaled to this longer side, keypoints in original pixels (new index: 1600; 0: full size)."),
    border_margin: Optional[int] = typer.Option(None, metavar="PX", help="Drop keypoints this many pixels from the image border, before the top-k cut (new index: 16; 0: keep them)."),
    links: Optional[int] = typer.Option(None, metavar="N", help="Verify each new image against this many candidates and link it to the views it matches confidently; queries follow the links (new index: 20; 0: no links)."),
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
             "links": links}
    scope = {"prune": prune, "exclude": exclude or (), "include_removed": include_removed}
    with RetrievalEngine.open_or_create(index_dir, weights=weights, **{k: v for k, v in given.items() if v is not None}) as engine:
        bar, update = _progress_bar("indexing", quiet)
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
    typer.echo(
        f"{len(report.added)} indexed, {len(report.unchanged)} unchanged, {len(report.skipped)} skipped, "
        f"{len(report.removed)} gone from disk{excluded} in {seconds:.1f} s -> {index_dir}"
    )


def _queries(arguments: list[Path]) -> list[tuple[Path, str | None]]:
    """The query files the arguments name, each with why it cannot be queried (None: it
    can): a file as given, a folder's images as indexing finds them (masks left out)."""
    from dalf_retrieval.scan import scan_images

    queries: list[tuple[Path, str | None]] = []
    for argument in arguments:
        if argument.is_dir():
            found = [(argument / entry.key, None) for entry in scan_images(argument)]
            queries += found or [(argument, "no images in this folder")]
        else:
            queries.append((argument, None if argument.is_file() else "no such file"))
    return queries


def _hit_json(hit) -> dict:
    return {"rank": hit.rank, "id": hit.id, "score": round(hit.score, 6), "verified": hit.verified,
            "significance": hit.significance, "confident": hit.confident,
            "path": hit.path, "absolute_path": hit.absolute_path, "label": hit.label}


@app.command()
@cli_errors
def query(
    images: list[Path] = typer.Argument(..., metavar="IMAGE", help="Query images, or folders searched recursively for them (*.mask.png files are masks, not queries)."),
    k: int = typer.Option(20, "-k", metavar="N", help="How many results per query."),
    mask: Optional[Path] = typer.Option(None, metavar="PATH", help="Object mask of the query image (one query only; otherwise the <stem>.mask.png beside each is used)."),
    index_dir: Path = INDEX_DIR,
    rerank: int = typer.Option(DEFAULT_SHORTLIST, metavar="N", help="Re-score this many first-stage candidates by verified local matches (0: the paper's plain BoVW ranking)."),
    expand: bool = typer.Option(False, "--expand", help="Query expansion from verified results: a second search with the best verified hits added to the query (slower, finds more views)."),
    exclude_self: bool = typer.Option(False, "--exclude-self", help="Leave each query's own image out of its results: the same file, or a byte-identical copy, indexed; still K results."),
    explain: Optional[Path] = typer.Option(None, metavar="DIR", help="Write a picture of the verified matches with each hit into this folder (a subfolder per query when there are several)."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Query a photo without a mask a second time: the region its confident best hit's matches cover, else the photo enlarged (finds more views of a small object)."),
    confident_only: bool = typer.Option(False, "--confident-only", help="Show only confident hits: verified matches beyond what unrelated images reach."),
    weights: Optional[Path] = WEIGHTS,
    as_json: bool = typer.Option(False, "--json", help='JSON Lines: one object per query, {"query": IMAGE, "hits": [...]}, or {"query": IMAGE, "error": why}.'),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar (shown on stderr for several queries)."),
) -> None:
    """The K indexed images most similar to each IMAGE, the model loaded once.

    A query that fails (unreadable, no keypoints) is reported, on stderr and as an error line with --json, and the others go on; the exit code is then 1."""
    from dalf_retrieval.engine import RetrievalEngine

    if k <= 0:
        raise DALFError(f"-k must be positive, got {k}")
    if rerank < 0:
        raise DALFError(f"--rerank must be >= 0, got {rerank}")
    if expand and rerank == 0:
        raise DALFError("--expand needs re-ranking; drop --rerank 0")
    if confident_only and rerank == 0:
        raise DALFError("--confident-only needs re-ranking, which finds the verified matches; drop --rerank 0")
    queries = _queries(images)
    several = len(queries) > 1 or any(image.is_dir() for image in images)
    if mask is not None and several:
        raise DALFError("--mask goes with one query image; with several, each uses the <stem>.mask.png beside it")
    failed = 0
    bar, update = _progress_bar("querying", quiet or len(queries) < 2)
    with RetrievalEngine.open(index_dir, weights=weights) as engine, bar:
        for done, (image, problem) in enumerate(queries, 1):
            message = None if problem is None else f"{image}: {problem}"
            try:
                if message is None:
                    exclude = engine.identical(image) if exclude_self else ()
                    hits = engine.query(image, k=k, mask=mask, rerank=rerank, expand=expand, exclude=exclude, refine=refine)
                    if confident_only:
                        hits = [h for h in hits if h.confident]
            except (ImageError, MaskError, NoFeaturesError) as err:  # this query's own: the others go on
                message = str(err) if str(err).startswith(f"{image}: ") else f"{image}: {err}"
            if message is not None:
                failed += 1
                console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)
                if as_json:
                    typer.echo(json.dumps({"query": str(image), "error": message.removeprefix(f"{image}: ")}))
            else:
                _print_hits(engine, image, mask, hits, explain, as_json, several, first=done == 1)
            update(done, len(queries), str(image))
    if failed:
        if several:
            console.print(f"{failed} of {len(queries)} queries failed", highlight=False)
        raise typer.Exit(1)


def _print_hits(engine, image: Path, mask: Optional[Path], hits: list, explain: Optional[Path], as_json: bool, several: bool, first: bool) -> None:
    """One query's results: a JSON line, or a text line per hit (under a header when there
    are several queries); with ``explain``, the match pictures (a subfolder per query)."""
    if explain is not None:
        from dalf_retrieval.rerank.pair import explain_hits

        folder = explain / image.with_suffix("").as_posix().strip("/").replace("/", "_") if several else explain
        written = explain_hits(engine, image, mask, hits, folder)
        console.print(f"{len(written)} match picture{'' if len(written) == 1 else 's'} -> {folder}", highlight=False)
    if as_json:
        typer.echo(json.dumps({"query": str(image), "hits": [_hit_json(h) for h in hits]}))
        return
    if several:
        typer.echo(("" if first else "\n") + f"==> {image} <==")
    reranked = any(h.verified is not None for h in hits)
    if reranked and not any(h.confident for h in hits):
        typer.echo("no confident match: nothing indexed shares more verified matches with this image than unrelated images do"
                   + ("; the closest:" if hits else ""))
    if hits:
        typer.echo(f"{'rank':>4}  {'score':>9}" + (f"  {'verified':>8}  {'sig':>6}  {'hit':<9}" if reranked else "") + "  path  [label]")
    for h in hits:
        verified = "" if h.verified is None else (
            f"  {h.verified:>8}  {h.significance:>6.1f}  {'confident' if h.confident else 'weak':<9}"
        )
        typer.echo(f"{h.rank:>4}  {h.score:>9.4f}{verified}  {h.path}  [{h.label}]")


@app.command()
@cli_errors
def match(
    image_a: Path = typer.Argument(..., metavar="IMAGE_A", help="First image."),
    image_b: Path = typer.Argument(..., metavar="IMAGE_B", help="Second image."),
    out: Optional[Path] = typer.Option(None, metavar="PATH", help="Write the two images side by side with the verified matches (PNG)."),
    method: str = typer.Option("dalf", metavar="NAME", help="Local features: dalf, dalf-fast, sift, orb or akaze."),
    mask_a: Optional[Path] = typer.Option(None, metavar="PATH", help="Mask of the first image (default: <stem>.mask.png beside it)."),
    mask_b: Optional[Path] = typer.Option(None, metavar="PATH", help="Mask of the second image (default: <stem>.mask.png beside it)."),
    border_margin: int = typer.Option(DEFAULT_BORDER_MARGIN, metavar="PX", help="Drop keypoints this many pixels from the image border, as new indexes do (0: keep them)."),
    lines: int = typer.Option(MAX_LINES, metavar="N", help="With --out: lines drawn, evenly spread over the matches (0: all; every match is marked)."),
    weights: Optional[Path] = WEIGHTS,
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """The verified correspondences between two images, as re-ranking counts them."""
    from dalf_retrieval.methods import make_method
    from dalf_retrieval.rerank.draw import draw_matches
    from dalf_retrieval.rerank.pair import match_pair

    if lines < 0:
        raise DALFError(f"--lines must be >= 0, got {lines}")
    result = match_pair(make_method(method, weights=weights), image_a, image_b, mask_a, mask_b, border_margin)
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

    bar, update = _progress_bar("restoring", quiet)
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
            lines = ((json.dumps(vars(r)) if as_json else f"{r.removed_at}  {r.absolute_path}") for r in engine.removed())
        else:
            lines = (json.dumps(vars(i)) if as_json else f"{i.id:>7}  {i.keypoints:>5}  {i.indexed_at or '-':<25}  {i.path}  [{i.label}]"
                     for i in engine.images())
        for line in lines:
            out.write(line + "\n")
    out.flush()  # here, where a reader gone away (| head) is still a quiet exit


@app.command("bench-retrieval")
@cli_errors
def bench_retrieval(
    images: Optional[list[int]] = typer.Option(None, "--images", metavar="N", help="Measure the engine at this many synthetic images (repeatable, e.g. --images 100000 --images 1000000): build, +1%, -100, latency, recall, memory, disk."),
    as_json: bool = typer.Option(False, "--json", help="With --images: one JSON object per size, one per line."),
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
        figures = bench.bench_indexing(weights=weights) if indexing else None
    scale = None
    if rerank_images:
        bar, update = _progress_bar(f"index of {rerank_images}", quiet)
        with bar:
            scale = bench.bench_rerank_at_scale(rerank_images, progress=update, weights=weights)
    typer.echo(bench.format_report(figures, scale))


DEFAULT_REAL = Path("../shared/data/real")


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
    bar, update = _progress_bar("measuring", quiet)
    with bar:
        sides = measure(dataset, images, queries, weights, update)
    typer.echo(format_report(sides))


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
    from dalf_retrieval.benchmark.synth import HARD_SIZE, PRESETS, DatasetSpec, make_dataset as generate

    if preset not in PRESETS:
        raise DALFError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if out.exists() and any(out.iterdir()):
        raise DALFError(f"{out}: exists and is not empty; choose a new folder")
    default_size = HARD_SIZE if preset == "hard" else DatasetSpec.size
    spec = DatasetSpec(objects, views, distractors, (width or default_size[0], height or default_size[1]), seed, preset)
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
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="PATH", help="DALF checkpoint to re-extract with under --repair (default: $DALF_WEIGHTS, the cache, a checked download)."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Verify an index: database integrity, stored features, vocabulary, histograms, vectors, orphan files."""
    from dalf_retrieval.check import check_index
    from dalf_retrieval.engine import RetrievalEngine

    engine = RetrievalEngine.open(index_dir, read_only=not repair, weights=weights)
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
    dataset: Path = typer.Argument(..., metavar="DATASET", help="Dataset folder (one folder per object; see README)."),
    methods: str = typer.Option("dalf,sift,orb", metavar="NAME,...", help="Comma-separated: dalf, dalf-fast, sift, orb, akaze."),
    out: Path = typer.Option(Path("benchmark_results"), metavar="DIR", help="Folder for results.json/.md and the plots."),
    vocab_size: Optional[int] = typer.Option(None, metavar="N", help="Visual words per method (default: the engine's, 2000; paper protocol: 300)."),
    sample: Optional[int] = typer.Option(None, metavar="N", help="Descriptors sampled evenly over the database images (default: the engine's, 100000; paper protocol: 10000)."),
    top_k: int = typer.Option(1024, "--top-k", metavar="N", help="Keypoints per image."),
    seed: int = typer.Option(0, metavar="N", help="Sampling and K-Means seed."),
    cache: bool = typer.Option(True, help="Reuse features extracted by an earlier run on the same files."),
    mask_margin: int = typer.Option(0, metavar="PX", help="Keep keypoints this many pixels inside the masks (0: the paper's protocol)."),
    max_side: int = typer.Option(DEFAULT_MAX_SIDE, metavar="PX", help="Extract from images downscaled to this longer side, as indexes do (0: full size)."),
    border_margin: int = typer.Option(DEFAULT_BORDER_MARGIN, metavar="PX", help="Drop keypoints this many pixels from the image border, as indexes do (0: keep them)."),
    rerank: int = typer.Option(DEFAULT_SHORTLIST, metavar="N", help="Re-score this many first-stage candidates per query, as 'query' does."),
    protocol: str = typer.Option("engine", metavar="NAME", help="engine (the engine's query path with its defaults) or paper (300 words, 10,000 samples, no re-ranking)."),
    query_masks: str = typer.Option("use", metavar="use|none", help="use: queries inside their masks; none: whole query photos against the masked database."),
    expand: bool = typer.Option(False, "--expand", help="Query with expansion from verified results, as 'query --expand' does."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Second pass of whole-photo queries (the region of the confident best hit's matches, else the photo enlarged), as 'query' does."),
    encodings: str = typer.Option("paper,tfidf,sqrt-tfidf", metavar="NAME,...", help="Histogram encodings to report, a row each per method (the engine's is sqrt-tfidf)."),
    query_keypoints: Optional[int] = typer.Option(None, metavar="N", help="Keypoints extracted per query (default: --top-k, as 'query' does)."),
    links: int = typer.Option(DEFAULT_LINK_CANDIDATES, metavar="N", help="Candidates verified per database image to link it to its views, as new indexes do (0: no links)."),
    weights: Optional[Path] = WEIGHTS,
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
            query_masks == "use", expand, max_side, weights, border_margin,
            tuple(e.strip() for e in encodings.split(",") if e.strip()), refine, query_keypoints, links,
        )
    typer.echo(paths["results.md"].read_text())
    for r in results:
        source = "cached features" if r.cached else "extracted now"
        typer.echo(f"{r.name}: {r.seconds_per_image:.3f} s per image ({source})")
    typer.echo(f"total {time.perf_counter() - start:.1f} s; pictures: {paths['accuracy_at_k.png']}, {paths['retrievals.png']}")


DEMO_SIZE = (512, 384)  # the demo's frames: the hard preset's small objects, at a size that indexes quickly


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
    import shutil

    from dalf_model.weights import resolve_weights
    from dalf_retrieval.benchmark import run_benchmark
    from dalf_retrieval.benchmark.dataset import load_dataset
    from dalf_retrieval.engine import IndexConfig, RetrievalEngine
    from dalf_retrieval.benchmark.synth import DatasetSpec, make_dataset as generate

    start = time.perf_counter()
    weights = resolve_weights(weights)  # before any work: missing weights are the first thing to know
    data, index_dir, results_dir = folder / "dataset", folder / "index", folder / "benchmark"
    for old in (data, index_dir):
        shutil.rmtree(old, ignore_errors=True)
    typer.echo(f"1/4 rendering a dataset of {objects} deformable objects x {views} hard views (cluttered scenes) -> {data}")
    generate(data, DatasetSpec(objects, views, max(2, objects // 2), DEMO_SIZE, 0, preset="hard"), _real_folder(real, True))
    parsed = load_dataset(data)
    typer.echo(f"2/4 indexing the {len(parsed.database)} database images (queries left out) -> {index_dir}")
    engine = RetrievalEngine.create(index_dir, IndexConfig(), weights=weights)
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
        results, paths = run_benchmark(data, ["dalf", "sift"], results_dir, progress_for=progress_for, weights=weights)
    typer.echo(paths["results.md"].read_text())
    typer.echo(f"done in {time.perf_counter() - start:.0f} s. Pictures: {paths['accuracy_at_k.png']} and {paths['retrievals.png']}")



@app.command()
@cli_errors
def serve(
    index_dir: Path = INDEX_DIR,
    collection: Optional[Path] = typer.Option(None, metavar="DIR", help="Folder uploads are written into and server-side paths must be in (default: the index's folder, when it has one)."),
    host: str = typer.Option("127.0.0.1", metavar="ADDRESS", help="Address to listen on; beyond loopback, writes need --token (or use --read-only)."),
    port: int = typer.Option(8000, metavar="PORT", help="Port to listen on (0: any free one)."),
    token: Optional[str] = typer.Option(None, envvar="DALF_SERVE_TOKEN", show_envvar=True, metavar="TOKEN", help="Token that write requests must send as 'Authorization: Bearer TOKEN' (at least 8 characters)."),
    read_only: bool = typer.Option(False, "--read-only", help="Serve queries only: no uploads, adds or removals."),
    workers: int = typer.Option(2, metavar="N", help="Queries extracted and searched at the same time."),
    weights: Optional[Path] = typer.Option(None, metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
    max_upload_mb: float = typer.Option(32.0, metavar="MB", help="Largest request body accepted."),
    max_pixels: int = typer.Option(40_000_000, metavar="PIXELS", help="Largest uploaded image (width x height), read from its header before it is decoded."),
    thumbnail_dir: Optional[Path] = typer.Option(None, metavar="DIR", help="Thumbnail cache (default: thumbnails/ in the user cache)."),
    thumbnail_cache_mb: int = typer.Option(512, metavar="MB", help="Most disk space the thumbnails take; the least recently used go first."),
    allowed_host: Optional[list[str]] = typer.Option(None, metavar="NAME", help="A host name the page may be reached by besides localhost, when listening on loopback (repeatable)."),
) -> None:
    """Serve the search page and the HTTP API (OpenAPI schema at /openapi.json) on an index."""
    from dalf_retrieval.server.run import serve as run_server
    from dalf_retrieval.server.settings import ServerSettings

    settings = ServerSettings(
        index_dir, collection=collection, host=host, port=port, token=token or None, read_only=read_only, workers=workers,
        weights=weights, max_upload_bytes=int(max_upload_mb * (1 << 20)), max_pixels=max_pixels, thumbnail_dir=thumbnail_dir,
        thumbnail_cache_bytes=thumbnail_cache_mb << 20, allowed_hosts=tuple(allowed_host or ()),
    )

    def announce(url: str, service) -> None:
        writes = {"off": "read-only", "token": "writes need the token", "open": "writes open to this machine"}[service.settings.writes]
        console.print(f"serving {escape(str(index_dir))} at {url} ({writes}); Ctrl-C stops", highlight=False, soft_wrap=True)

    console.print("loading the model...", highlight=False)
    run_server(settings, log_level="info" if VERBOSE["on"] else "warning", announce=announce)


@app.command("bench-serve")
@cli_errors
def bench_serve(
    index_dir: Optional[Path] = typer.Option(None, "--index-dir", metavar="DIR", help="Index to query (default: a temporary index of the built-in 640x480 sample photos)."),
    clients: int = typer.Option(8, metavar="N", help="Concurrent clients, each on its own connection."),
    queries: int = typer.Option(200, metavar="N", help="Queries in all."),
    workers: int = typer.Option(2, metavar="N", help="The server's query workers."),
    k: int = typer.Option(20, "-k", metavar="K", help="Hits per query."),
    rerank: int = typer.Option(DEFAULT_SHORTLIST, metavar="N", help="First-stage candidates re-scored per query (0: none)."),
    timeout: float = typer.Option(600.0, metavar="SECONDS", help="Stop sending after this long, whatever is left."),
    weights: Optional[Path] = typer.Option(None, metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
) -> None:
    """Load-test the HTTP service on 127.0.0.1: errors, p50/p95 latency and throughput."""
    from dalf_retrieval.benchmark import serve_load

    with console.status("load test...") as status:
        report = serve_load.bench_serve(index_dir, clients, queries, workers, k, rerank, timeout, weights, status.update)
    typer.echo(serve_load.format_report(report, k, rerank))
    if report.errors:
        raise typer.Exit(1)
