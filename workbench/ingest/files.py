"""Run-log file helpers: format sniffing (atomic outputs and hashes are :mod:`workbench.files`)."""

from __future__ import annotations

import os
from pathlib import Path

from workbench.errors import LogError

MCAP_MAGIC = b"\x89MCAP0\r\n"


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
