"""The ``dalf-retrieve`` application and what its commands share: the error handler (library
errors become one-line messages on stderr with exit code 1, never a traceback), the
``--verbose`` switch, common options and progress bars."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path

import click
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from dalf_model import DALFError
from dalf_retrieval.results import Stage

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Deformable-object retrieval with DALF features.")
console = Console(stderr=True)


REMEDIES = {"repair": "dalf-retrieve check --repair", "index": "dalf-retrieve index DB_DIR"}  # a library error's remedy, as a command
VERBOSE = {"on": False}  # set by --verbose, read when an unexpected error is reported
INDEX_DIR = typer.Option(Path("index_data"), "--index-dir", metavar="DIR", help="Index directory.")
PRECISION_HELP = ("DALF precision: float32, bfloat16, float32-openvino, int8-hardnet, int8 (the last three on OpenVINO) "
                  "or auto (the fastest on this CPU of those as accurate as float32: all but int8).")
WEIGHTS = typer.Option(None, "--weights", metavar="PATH", help="DALF checkpoint (default: $DALF_WEIGHTS, the cache, a checked download).")
# a query's filters (``QueryConfig.labels``, ``under``, ``since``), the same on every command that searches
LABELS = typer.Option(None, "--label", metavar="LABEL", help="Only images of this label (repeat for several: any of them).")
UNDER = typer.Option("", "--under", metavar="FOLDER", help="Only images whose key (as 'list' shows it) is under this folder of the collection.")
SINCE = typer.Option("", "--since", metavar="TIME", help="Only images indexed at or after this time: ISO 8601 (2026-12-21, 2026-12-21T09:30), UTC unless it names a zone.")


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
            remedy = REMEDIES.get(getattr(err, "remedy", None) or "")
            message = f"{err} ({remedy})" if remedy else str(err)
            console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/yellow]")
            raise typer.Exit(130) from None
        except BrokenPipeError:  # the reader went away (| head): stop quietly, as other tools do
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
            raise typer.Exit(1) from None
        except (typer.Exit, typer.Abort, click.ClickException):
            raise
        except Exception as err:  # a full disk, a bug or an unforeseen fault: never a bare traceback
            from dalf_retrieval.ingest import disk_full  # here: its imports are not the start-up's

            if disk_full(err):
                where = f" at {err.filename}" if getattr(err, "filename", None) else ""
                console.print(f"[red]error:[/red] the disk is full{escape(where)}; what was written before is kept: "
                              "free some space and run it again", highlight=False, soft_wrap=True)
                raise typer.Exit(1) from None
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



class DeferredProgress(Progress):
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


def progress_bar(description: str, quiet: bool):
    """A rich progress bar (rate, ETA) and the callback the engine reports to."""
    bar = DeferredProgress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, disable=quiet,
        redirect_stdout=sys.stdout.isatty(),  # output to a file or pipe goes there, not above the bar
    )
    task = bar.add_task(description, total=None, rate="")
    start = time.perf_counter()

    def update(done: int, total: int, key: str) -> None:
        if isinstance(key, Stage):  # the work after the images: its name, its count (or a pulse), its own clock
            if bar.tasks[0].description != key:
                bar.reset(task, description=key, completed=done, rate="")
            bar.update(task, completed=done)
            bar.tasks[0].total = total or None  # rich's update leaves the total alone when given None
            return
        rate = done / max(time.perf_counter() - start, 1e-9)
        bar.update(task, description=description, completed=done, total=total, rate=f"{rate:.2f} img/s")

    return bar, update


@contextlib.contextmanager
def method_bars(quiet: bool):
    """Yields ``progress_for(method)``: a new progress bar per method, all stopped on exit."""
    bars = []

    def progress_for(name: str):
        bar, update = progress_bar(f"{name:<6}", quiet)
        bars.append(bar)
        return update

    try:
        yield progress_for
    finally:
        for bar in bars:
            bar.stop()


def printable(text: str) -> str:
    """``text`` on one line of a terminal: control characters (a newline in a file name)
    and undecodable bytes written as escapes."""
    return "".join(c if c.isprintable() or c == " " else c.encode("unicode_escape").decode("ascii") for c in text)


def query_error_message(image: Path, err: Exception) -> str:
    """Why a query failed, prefixed by its file (once)."""
    return str(err) if str(err).startswith(f"{image}: ") else f"{image}: {err}"


def report_query_error(image: Path, message: str, as_json: bool) -> None:
    """A failed query on stderr, and as its error line with --json."""
    console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)
    if as_json:
        typer.echo(json.dumps({"query": str(image), "error": message.removeprefix(f"{image}: ")}))
