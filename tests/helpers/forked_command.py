"""``dalf-retrieve`` in a child process forked from a fork server (``ForkedCommand``), with
two test knobs, the indexing itself untouched: each image read ``pace`` seconds slower, so
that SIFT indexes at the pace of DALF on a laptop (a batch an image or two, time to look and
query in between); and SIGKILL at an exact moment: the ``nth`` call of a step of an update,
whatever the machine's speed.

Why a fork server: a child forked from the test process itself inherits the state of what
that process has run: thread pools (OpenCV's, OpenMP's, PyTorch's) without their threads, and,
in the worker that quantised the run's int8 models, NNCF's state, which leaves a process
crashing (SIGSEGV) on its next SIGINT (``openvino_runtime.probe_seconds_apart``). About one
full run in five, such a child crashed (the Ctrl-C test's exited -11) or its parent died. The fork server is a fresh
interpreter that imports the command line once and never runs it; every child is forked from
it, so it starts as a fresh process would, without the seconds of imports, and in a session
of its own, which nothing signalling the test's process group reaches."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path

SERVER = multiprocessing.get_context("forkserver")
# what the index command imports, the verifier's lazy imports (scipy's, a second) too
SERVER.set_forkserver_preload(["dalf_retrieval.cli", "dalf_retrieval.engine", "dalf_retrieval.ingest", "scipy.spatial", "scipy.stats",
                               "PIL.PngImagePlugin", "forked_command"])


def kill_at(owner, name: str, nth: int, matches=lambda *args: True) -> None:
    """SIGKILL this process at the ``nth`` call of ``owner.name`` whose arguments match."""
    real, calls = getattr(owner, name), []

    def hooked(*args, **kwargs):
        if matches(*args):
            calls.append(1)
            if len(calls) == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)

    setattr(owner, name, hooked)


def knobs(pace: float, kill: tuple[str, int]) -> None:
    """In the child, before the command: the pace of its reads, and where it is killed
    (``kill``: a step of an update, in the order an update meets them, and which call)."""
    from dalf_retrieval import ingest
    from dalf_retrieval.index.store import Store

    if pace:
        read = ingest.load_image
        ingest.load_image = lambda path: (time.sleep(pace), read(path))[1]
    point, nth = kill
    if point == "extraction":  # reading the nth new image, the batch before it not committed
        kill_at(ingest, "load_image", nth)
    elif point == "rows":  # a batch's features stored, its rows not yet
        kill_at(Store, "add_images", nth)
    elif point == "vocabulary":  # the new vocabulary's file written, the histograms not switched to it
        kill_at(Store, "set_words", nth)
    elif point == "vectors":  # the checkpoint's FAISS file written, its state file complete but not renamed
        kill_at(os, "replace", nth, lambda src, dst: Path(dst).name.startswith("vectors-") and str(dst).endswith(".npz"))
    elif point == "links":  # every image indexed and searchable, the new images' links verified but not stored
        kill_at(Store, "add_links", nth)
    elif point != "none":
        raise SystemExit(f"unknown kill point {point}")


def _command_line(args: tuple[str, ...], output: Path, pace: float, kill: tuple[str, int]) -> None:
    """The child: ``dalf-retrieve args`` with the knobs set, its stdout and stderr in
    ``output``.out and .err; it exits with the command's code."""
    from dalf_retrieval.cli import app

    os.setsid()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a terminal's Ctrl-C
    for fd, suffix in ((1, ".out"), (2, ".err")):
        with open(output.with_suffix(suffix), "w") as file:
            os.dup2(file.fileno(), fd)
    sys.stdout, sys.stderr = open(1, "w", buffering=1, closefd=False), open(2, "w", buffering=1, closefd=False)
    knobs(pace, kill)
    app(list(args), prog_name="dalf-retrieve")


class ForkedCommand:
    """``dalf-retrieve args`` running in a child forked from the fork server: what a fresh
    process is to the command (its own stdout and stderr, Ctrl-C raising KeyboardInterrupt,
    the knobs set there only). Reads as a ``subprocess.Popen``."""

    def __init__(self, output: Path, *args: str, pace: float = 0, kill: tuple[str, int] = ("none", 0)) -> None:
        self.output = output
        self.process = SERVER.Process(target=_command_line, args=(args, output, pace, kill))
        self.process.start()

    @property
    def returncode(self) -> int | None:
        """As subprocess's: the exit code, minus the signal that killed it, None while it runs."""
        return self.process.exitcode

    @property
    def stdout(self) -> str:
        return self._written(".out")

    @property
    def stderr(self) -> str:
        return self._written(".err")

    def _written(self, suffix: str) -> str:
        path = self.output.with_suffix(suffix)
        return path.read_text() if path.exists() else ""  # not there: the child died before it was made

    def send_signal(self, sig: int) -> None:
        os.kill(self.process.pid, sig)

    def wait(self, timeout: float) -> int | None:
        self.process.join(timeout)
        return self.returncode

    def kill(self) -> None:
        self.process.kill()
        self.process.join()
