"""Creating and opening an index directory: the writer lock, the format check, the recorded
configuration, and the check that a feature method is the one the index was built with."""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Union

from dalf_model.precisions import resolve_precision, runnable_precision

from . import __version__
from .config import IndexConfig, config_from_info, validate
from .errors import IncompatibleIndexError, IndexNotFoundError, RetrievalError
from .index.directory import CREATING_FILE, DB_FILE, index_state, refuse_unusable, writer_active, writer_lock
from .index.store import Store, now
from .methods import ENGINE_METHODS, DALFMethod, FeatureMethod, make_method

if TYPE_CHECKING:
    from dalf_model import DALFExtractor

MethodSource = Union[FeatureMethod, "DALFExtractor", None]


@dataclass(frozen=True)
class Opened:
    """What opening or creating an index took: its database, its lock (None: a reader), the
    configuration it records, and the feature method when one was given or made."""

    directory: Path
    store: Store
    config: IndexConfig
    read_only: bool
    lock: object | None
    method: FeatureMethod | None


def as_method(method: FeatureMethod | DALFExtractor, config: IndexConfig) -> FeatureMethod:
    """A feature method for ``config`` (a DALF extractor is wrapped as its DALF method).
    Importing the extractor's module would import torch (seconds) for SIFT or ORB too: a
    DALF extractor given has loaded it already."""
    extractor = sys.modules.get("dalf_model.extractor")
    if extractor is not None and isinstance(method, extractor.DALFExtractor):
        method = DALFMethod(method, top_k=config.top_k)
    if method.top_k != config.top_k:
        raise RetrievalError(f"the {method.name} method keeps {method.top_k} keypoints, the index {config.top_k}")
    return method


def built_with(store: Store) -> str:
    """The identity of the feature method (a DALF checkpoint's sha256) the index was built with."""
    return str(store.info()["method_identity"])


def check_method(method: FeatureMethod, config: IndexConfig, store: Store, directory: Path) -> FeatureMethod:
    """``method`` when it is the one the index was built with, with the same model; else the
    error says what the index needs."""
    if method.engine_name != config.method:
        raise IncompatibleIndexError(
            f"{directory}: built with {config.method} features, not {method.engine_name}; "
            f"query it with {config.method} or build another index"
        )
    expected = built_with(store)
    if method.identity != expected:
        what = "model weights" if config.method == "dalf" else f"{config.method} from"
        raise IncompatibleIndexError(
            f"{directory}: built with {what} {expected[:12]}..., not {method.identity[:12]}...; rebuild the index or use those"
        )
    return method


def load_method(config: IndexConfig, store: Store, directory: Path, weights: str | os.PathLike | None) -> FeatureMethod:
    """The feature method the index was built with, made again (a DALF one from ``weights``)
    and checked; a method the engine does not make (one given as an object) must be given."""
    if config.method not in ENGINE_METHODS:
        raise IncompatibleIndexError(
            f"{directory}: built with the feature method {config.method!r}, which the engine does not make; open it with that method given"
        )
    return check_method(make_method(config.method, config.top_k, runnable_precision(config.precision), weights), config, store, directory)


def check_options(config: IndexConfig, options: dict[str, object], directory: Path) -> None:
    """Refuse ``IndexConfig`` options that differ from what an existing index was built with."""
    if "precision" in options and config.method == "dalf":
        options = {**options, "precision": resolve_precision(str(options["precision"]))}
    clashes = {k: v for k, v in options.items() if getattr(config, k) != v}
    if clashes:
        stored = ", ".join(f"{k}={getattr(config, k)}" for k in clashes)
        raise IncompatibleIndexError(f"{directory}: this index was built with {stored}; use another index directory for other settings")


def _release(store: Store | None, lock) -> None:
    """Close what an opening or creation that failed had taken."""
    if store is not None:
        store.close()
    if lock is not None:
        lock.close()


def create_index(
    directory: Path, config: IndexConfig, feature_method: MethodSource, weights: str | os.PathLike | None,
) -> Opened:
    """A new, empty index in ``directory``, held for writing; the method is the one given,
    or the one ``config`` names loaded (a DALF one from ``weights``)."""
    validate(config, None if feature_method is None else getattr(feature_method, "engine_name", "dalf"))
    refuse_unusable(directory, index_state(directory))
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RetrievalError(f"{directory}: cannot create the index directory ({err.strerror})") from None
    lock, store = writer_lock(directory), None  # the lock before anything is created or removed
    try:
        state = index_state(directory)  # again: another process may have created it meanwhile
        if state == "ready":
            raise RetrievalError(f"{directory}: an index exists here already; open it instead")
        refuse_unusable(directory, state)
        if feature_method is None:
            precision = resolve_precision(config.precision) if config.method == "dalf" else "float32"
            feature_method = make_method(config.method, config.top_k, precision, weights)
        method = as_method(feature_method, config)
        config = replace(config, precision=method.precision)
        (directory / CREATING_FILE).touch()
        for leftover in (DB_FILE, DB_FILE + "-wal", DB_FILE + "-shm"):  # of a creation cut short
            (directory / leftover).unlink(missing_ok=True)
        store = Store(directory / DB_FILE)
        store.set_info(
            package_version=__version__,
            created_at=now(),
            method_identity=method.identity,
            **({"weights_sha256": method.identity} if config.method == "dalf" else {}),
            generation=0,
            vectors_generation=-1,
            **asdict(config),
        )
        (directory / CREATING_FILE).unlink()
    except BaseException:
        _release(store, lock)
        raise
    return Opened(directory, store, config, False, lock, method)


def open_index(directory: Path, feature_method: MethodSource, read_only: bool) -> Opened:
    """An existing index, for reading or (holding its writer lock) for writing; a given
    ``feature_method`` must be the one it was built with."""
    state = index_state(directory)
    if state == "absent":
        raise IndexNotFoundError(f"{directory}: no index here; build one by indexing a folder", remedy="index")
    if state == "creating" and writer_active(directory):
        raise IndexNotFoundError(f"{directory}: the index is being built by another process; try again when it has its first images")
    if state == "creating":
        raise IndexNotFoundError(f"{directory}: the index's creation was cut short; indexing its folder again creates it", remedy="index")
    refuse_unusable(directory, state)
    lock, store = None if read_only else writer_lock(directory), None  # a writer's first check: may it write?
    try:
        store = Store(directory / DB_FILE, read_only=read_only)
        config = config_from_info(store.info(), directory)
        method = None if feature_method is None else check_method(as_method(feature_method, config), config, store, directory)
    except BaseException:
        _release(store, lock)
        raise
    return Opened(directory, store, config, read_only, lock, method)
