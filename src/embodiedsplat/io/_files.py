"""Where exports are written: a path (atomically, via a unique temporary file and a rename) or an open binary file."""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch

Destination = str | os.PathLike | BinaryIO


def as_numpy(t) -> np.ndarray:
    return t.detach().to("cpu").numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


@contextlib.contextmanager
def open_destination(dest: Destination) -> Iterator[BinaryIO]:
    """Yield a binary file for ``dest``.

    A path is written to a unique temporary file beside it and renamed over it on success, so a reader
    (or a concurrent writer of the same path) sees either the old file or a complete new one, never a torn one.
    A file object is written in place and left open.
    """
    if hasattr(dest, "write"):
        yield dest  # type: ignore[misc]
        return
    path = Path(dest)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    # O_EXCL: the name is ours alone; mode 0o666 less the umask, as open() would give the final file
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
