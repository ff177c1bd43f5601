"""Finding, checking and loading the released DALF checkpoint.

Resolution order: an explicit path, then the ``DALF_WEIGHTS`` environment variable, then
the user cache directory (``DALF_CACHE_DIR`` or ``$XDG_CACHE_HOME/dalf_retrieval`` or
``~/.cache/dalf_retrieval``), then a download from the official URL. Every file is checked
against the official sha256 before use unless the caller passes ``sha256=None``, or it is a
checkpoint ``dalf-retrieve train`` wrote: those carry their training state beside the
weights (``TRAINING_CHECKPOINT_KEY``) and are checked by their zip records' CRCs and the
strict load instead.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import tempfile
import urllib.request
from pathlib import Path

from typing import TYPE_CHECKING

from .errors import WeightsError

if TYPE_CHECKING:
    from torch import nn

logger = logging.getLogger(__name__)

WEIGHTS_FILENAME = "dalf_ts-fl_final.pth"
WEIGHTS_URL = "https://github.com/verlab/DALF_CVPR_2023/raw/main/weights/model_ts-fl_final.pth"
WEIGHTS_SHA256 = "ffe8160a64a3f33b267e5a7d5a0390ab1703674305cda7626c4fce8fbcae296b"
ENV_WEIGHTS = "DALF_WEIGHTS"
ENV_CACHE_DIR = "DALF_CACHE_DIR"
DOWNLOAD_TIMEOUT_S = 30
TRAINING_CHECKPOINT_KEY = "dalf_training_checkpoint"  # its value: the checkpoint format version


def cache_dir() -> Path:
    """The directory where downloaded weights are kept."""
    if os.environ.get(ENV_CACHE_DIR):
        return Path(os.environ[ENV_CACHE_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "dalf_retrieval"


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def verify(path: Path, sha256: str | None, trained_ok: bool = True) -> Path:
    """Return ``path`` if it exists and has the expected checksum (or, with ``trained_ok``,
    is a training checkpoint), else raise WeightsError."""
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    if sha256 is not None:
        actual = file_sha256(path)
        if actual != sha256 and not (trained_ok and is_training_checkpoint(path)):
            raise WeightsError(
                f"{path}: sha256 {actual[:12]}... does not match the DALF weights ({sha256[:12]}...); "
                "refusing to load it"
            )
    return path


def download(url: str, target: Path, sha256: str | None) -> Path:
    """Download ``url`` to ``target`` atomically, checking the checksum before moving it in."""
    target.parent.mkdir(parents=True, exist_ok=True)
    logger.info("downloading DALF weights from %s", url)
    handle, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=".download-", suffix=".part")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(handle, "wb") as out, urllib.request.urlopen(url, timeout=DOWNLOAD_TIMEOUT_S) as response:
            for chunk in iter(lambda: response.read(1 << 20), b""):
                out.write(chunk)
        verify(tmp, sha256, trained_ok=False)  # a download must be the released file itself
        os.replace(tmp, target)
    except WeightsError as err:
        raise WeightsError(f"{url}: downloaded file refused: {err}") from None
    except OSError as err:
        raise WeightsError(
            f"cannot download the DALF weights ({err}); download {url} yourself and put it at "
            f"{target}, or set {ENV_WEIGHTS} to its path"
        ) from None
    finally:
        tmp.unlink(missing_ok=True)
    return target


def resolve_weights(
    weights: str | os.PathLike | None = None,
    *,
    sha256: str | None = WEIGHTS_SHA256,
    url: str = WEIGHTS_URL,
    allow_download: bool = True,
) -> Path:
    """Find the checkpoint file: explicit path > $DALF_WEIGHTS > user cache > download."""
    if weights is not None:
        return verify(Path(weights).expanduser(), sha256)
    if os.environ.get(ENV_WEIGHTS):
        return verify(Path(os.environ[ENV_WEIGHTS]).expanduser(), sha256)
    cached = cache_dir() / WEIGHTS_FILENAME
    if cached.is_file():
        return verify(cached, sha256)
    if not allow_download:
        raise WeightsError(f"no DALF weights: put {WEIGHTS_FILENAME} at {cached} or set {ENV_WEIGHTS}")
    return download(url, cached, sha256)


def read_checkpoint(path: Path) -> dict:
    """The file's contents (``weights_only=True``): a plain state dict like the released
    weights, or a training checkpoint whose ``"model"`` is one."""
    import torch  # here: resolving and checking a file needs no PyTorch

    return torch.load(path, map_location="cpu", weights_only=True)


def is_training_checkpoint(path: Path) -> bool:
    """Whether ``path`` is a checkpoint written by the training code."""
    try:
        contents = read_checkpoint(path)
        return isinstance(contents, dict) and TRAINING_CHECKPOINT_KEY in contents
    except Exception:  # noqa: BLE001 - anything unreadable is simply not one
        return False


def load_state(model: nn.Module, path: Path) -> None:
    """Load the weights of a plain state dict or a training checkpoint strictly into ``model``."""
    try:
        state = read_checkpoint(path)
        trained = isinstance(state, dict) and TRAINING_CHECKPOINT_KEY in state
        model.load_state_dict(state["model"] if trained else state, strict=True)
    except (RuntimeError, OSError, ValueError, KeyError, TypeError, AttributeError, EOFError, pickle.UnpicklingError) as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise WeightsError(f"{path}: not a DALF checkpoint ({first_line})") from None
