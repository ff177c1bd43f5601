"""Ray for this process, shared by distributed indexing (``extraction``) and collections of
shards (``shards``): the instance this process initialised already, else a new local one or
the cluster at an address. Ray is an optional dependency, imported on first use."""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator

from ..errors import RetrievalError

INSTALL_HINT = 'pip install "dalf-retrieval[ray]"'


def import_ray(purpose: str = "distributed extraction"):
    """The ``ray`` module, or a one-line error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RetrievalError(f"{purpose} needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def first_line(err: BaseException) -> str:
    """An exception's first line (its type's name when it has no text)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def start_ray(ray, address: str | None, cpus: int | None = None) -> bool:
    """Ray for this process: the instance initialised already (False: it is not ours to
    shut down), else a new local one with ``cpus`` CPUs (None: all) or, at ``address``
    ("host:port" or "auto"), that cluster joined (True). Workers' output stays in Ray's logs."""
    if ray.is_initialized():
        if address is not None:
            raise RetrievalError(f"Ray is initialised in this process already; cannot also join {address}")
        return False
    if address is not None:
        check_reachable(address)
    local = {"num_cpus": cpus, "include_dashboard": False} if address is None else {}
    try:
        ray.init(address=address or "local", log_to_driver=False, configure_logging=False, **local)
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise RetrievalError(f"cannot {'start Ray' if address is None else f'reach the Ray cluster at {address}'}: {first_line(err)}") from None
    return True


@contextlib.contextmanager
def ray_session(ray, address: str | None, cpus: int | None = None) -> Iterator[None]:
    """``start_ray`` for a block, and the instance shut down after it when it was started here."""
    started = start_ray(ray, address, cpus)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def check_reachable(address: str) -> None:
    """Refuse a "host:port" nobody listens on: Ray itself would retry for many minutes."""
    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():  # "auto", "ray://...": left to Ray
        return
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as err:
        raise RetrievalError(f"cannot reach the Ray cluster at {address}: {err.strerror or err}") from None
