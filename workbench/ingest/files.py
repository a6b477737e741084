"""File helpers shared by the readers and writers: atomic outputs, hashes, format sniffing."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from workbench.errors import LogError, OutputError

MCAP_MAGIC = b"\x89MCAP0\r\n"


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


def sniff_format(path: str | os.PathLike) -> str:
    """``"mcap"``, ``"parquet"``, ``"csv"`` or ``"klipper"`` from the file's first bytes (not its name)."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.is_dir():
        raise LogError(f"{p}: is a directory, expected a run log file")
    with open(p, "rb") as f:
        head = f.read(512)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if p.suffix.lower() == ".mcap":
        from workbench.errors import LogFormatError

        raise LogFormatError(f"{p}: not an MCAP file (it does not start with the MCAP magic bytes 89 4D 43 41 50 30 0D 0A)")
    if head.startswith(b"PAR1"):
        return "parquet"
    if head.lstrip().startswith(b"#time,accel_x"):
        return "klipper"
    # a CSV run log: '# key = value' lines, then the header row starting with t_s (or t_dev_s)
    with open(p, "rb") as f:
        for _ in range(1000):
            line = f.readline(1 << 16)
            if not line.startswith(b"#"):
                if line.startswith((b"t_s,", b"t_dev_s,")) or line.strip() in (b"t_s", b"t_dev_s"):
                    return "csv"
                break
    from workbench.errors import LogFormatError

    if head[:4] == MCAP_MAGIC[:4]:
        raise LogFormatError(f"{p}: not an MCAP file (it does not start with the MCAP magic bytes 89 4D 43 41 50 30 0D 0A)")
    raise LogFormatError(
        f"{p}: not a run log: expected MCAP, Parquet, a CSV run log (column t_s or t_dev_s) or a Klipper accelerometer CSV (#time,accel_x,...)"
    )
