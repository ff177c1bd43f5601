"""The ``dalf-retrieve`` command line: a thin shell over the library.

Library errors become one-line messages on stderr with exit code 1, never a traceback.
"""

from __future__ import annotations

import functools
import json
import logging
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console

from dalf_model import DALFError, load_dalf

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Deformable-object retrieval with DALF features.")
console = Console(stderr=True)


def cli_errors(command):
    """Turn library exceptions into a one-line error and exit code 1."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except DALFError as err:
            console.print(f"[red]error:[/red] {err}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/yellow]")
            raise typer.Exit(130) from None

    return wrapper


@app.callback()
def main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log what the library does.")) -> None:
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
    weights: Optional[Path] = typer.Option(None, help="DALF checkpoint (default: $DALF_WEIGHTS, cache, download)."),
) -> None:
    """Time extraction in exact (float32) and fast (bfloat16) mode on bundled photographs."""
    from dalf_model import bench

    with console.status("timing DALF extraction..."):
        results = bench.run(width=width, height=height, repeats=repeats, top_k=top_k, threads=threads, weights=weights)
    typer.echo(bench.format_report(results, width, height))
