"""File helpers every layer may use: atomic outputs and file hashes (the base layer: imports only
:mod:`workbench.errors`)."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from workbench.errors import OutputError


@contextmanager
def atomic_outputs(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """Yield temporary paths beside ``paths``; on success move them into place, on failure delete them.

    Nothing is left at ``paths`` after a failure (an existing file there is kept unchanged), so a
    reader never sees a partial output. With several paths the renames happen after all were written.
    """
    finals = [Path(p) for p in paths]
    for p in finals:
        if not p.parent.is_dir():
            raise OutputError(f"{p}: directory {p.parent} does not exist")
        if p.is_dir():
            raise OutputError(f"{p}: is a folder; the output is a file (give its name)")
    temps = [p.with_name(f".{p.name}.tmp-{os.getpid()}") for p in finals]
    try:
        yield temps
        for t, p in zip(temps, finals):
            os.replace(t, p)
    except OSError as exc:  # the file system refused (permissions, a name too long, a full disk): nothing was written
        name = next((str(p) for t, p in zip(temps, finals) if exc.filename in (str(t), t.name)), exc.filename or finals[0])
        raise OutputError(f"{name}: cannot write it: {exc.strerror or exc}") from None
    finally:
        for t in temps:
            if t.exists():
                t.unlink()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
