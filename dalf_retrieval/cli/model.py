"""The model's commands: extract, validate, train, bench-extract."""

from __future__ import annotations

import contextlib
import json
import signal
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from dalf_model import DALFError

from .app import PRECISION_HELP, WEIGHTS, app, cli_errors, console


@app.command()
@cli_errors
def extract(
    image: Path = typer.Argument(..., metavar="IMAGE", help="Image file to extract features from."),
    mask: Optional[Path] = typer.Option(None, metavar="PATH", help="Object mask (non-zero = object), same size as the image."),
    top_k: int = typer.Option(1024, "--top-k", "-k", metavar="N", help="Most keypoints to keep."),
    out: Optional[Path] = typer.Option(None, metavar="PATH", help="Write keypoints, scores and descriptors to this .npz file."),
    precision: str = typer.Option("float32", metavar="NAME", help=PRECISION_HELP),
    max_side: int = typer.Option(0, metavar="PX", help="Extract from the image downscaled to this longer side, keypoints in its original pixels (0: full size)."),
    weights: Optional[Path] = WEIGHTS,
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary instead of text."),
) -> None:
    """Extract DALF keypoints and descriptors from one image."""
    from dalf_model import load_dalf
    from dalf_model.image_io import load_image
    from dalf_retrieval.methods import DALFMethod, bounded_features

    if max_side and max_side < 64:
        raise DALFError(f"--max-side must be 0 (no limit) or at least 64 pixels, got {max_side}")
    method = DALFMethod(load_dalf(weights, precision=precision), top_k=top_k)
    start = time.perf_counter()
    features = bounded_features(method, load_image(image), mask, max_side=max_side)  # the one resizer, as indexes use it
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
    precision: str = typer.Option("float32", metavar="NAME", help=PRECISION_HELP),
    weights: Optional[Path] = WEIGHTS,
    against: Optional[str] = typer.Option(None, metavar="PATH", help="Also run this checkpoint ('released': the released weights) on the same pairs and print the change, pair by pair."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON object instead of text."),
) -> None:
    """Matching score and mean matching accuracy at 3 px of a DALF checkpoint on fixed synthetic pairs
    (photometric change, homography, thin-plate-spline warp) of IMAGES_DIR: the figure that tells whether training helps."""
    from dalf_model import load_dalf
    from dalf_model.train.validation import evaluate, paired_change, validation_pairs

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
    modes: Optional[str] = typer.Option(None, metavar="MODE,...", help="Comma-separated: literal (the unoptimised baseline), float32, bfloat16, float32-openvino, int8-hardnet, int8 (OpenVINO). Default: all this installation runs."),
    profile: bool = typer.Option(False, help="Also print a per-stage profile (time, GFLOP, GFLOP/s) of each PyTorch precision."),
    weights: Optional[Path] = WEIGHTS,
) -> None:
    """Time extraction in each mode on bundled photographs, on this CPU (described first)."""
    from dalf_model import bench, load_dalf

    chosen = tuple(mode.strip() for mode in (modes or ",".join(bench.default_modes())).split(",") if mode.strip())
    unknown = [mode for mode in chosen if mode not in bench.MODES]
    if unknown or not chosen:
        raise DALFError(f"unknown mode {', '.join(unknown) or '(none given)'}; choose from {', '.join(bench.MODES)}")
    with console.status("timing DALF extraction..."):
        results = bench.run(chosen, width=width, height=height, repeats=repeats, top_k=top_k, threads=threads, weights=weights)
    typer.echo(bench.format_report(results, width, height))
    if profile:
        image = bench.sample_images(width, height)[0]
        for precision in (mode for mode in chosen if mode in bench.PROFILED):
            with console.status(f"profiling {precision}..."):
                stages = bench.profile_stages(load_dalf(weights, precision=precision), image, repeats, top_k)
            typer.echo("\n" + bench.format_profile(stages, precision))
