"""Atomic file writes: write to a temporary file in the same folder, then rename. Here, below
both packages, so that training checkpoints and the engine's files share one mechanism."""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomically(target: Path, write: Callable[[Path], None], suffix: str = "") -> None:
    """Call ``write(tmp_path)`` and move the result onto ``target`` only once it is complete."""
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp" + suffix)
    os.close(handle)
    tmp = Path(name)
    try:
        try:
            write(tmp)
        except (OSError, RuntimeError) as err:
            if out_of_room(err):
                raise OSError(errno.ENOSPC, f"no room on the disk for {target.name}", str(target.parent)) from None
            raise
        os.chmod(tmp, 0o666 & ~current_umask())
        with open(tmp, "rb") as written:
            os.fsync(written.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def out_of_room(err: BaseException) -> bool:
    """Whether a failed write ran out of disk space: the OS's error, a short write as numpy
    reports it (no error number: "109056 requested and 47072 written"), or a library's
    error quoting the OS's words (FAISS: "... No space left on device")."""
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(err)
    if isinstance(err, OSError) and err.errno is None and " requested and " in text and " written" in text:
        return True
    return os.strerror(errno.ENOSPC) in text or os.strerror(errno.EDQUOT) in text
