"""Run logs: the schema, MCAP/CSV/Parquet/Klipper readers and writers, validation, clock alignment.

Public API::

    run = read_run("datasets/frf_x.mcap")            # any format, validated, internal units
    run = read_run("run.csv", accel="klipper.csv")   # join a separate accelerometer log
    write_run(run, "out.parquet")                    # atomic; .mcap (block|sample), .csv, .parquet
    clock = estimate_clock(run)                      # accelerometer clock offset and drift
    acc = resample_accel(run, clock)                 # accelerometer on the controller grid
"""

from workbench.ingest.io import FORMATS, from_simulated, join_accel, read_run, write_run
from workbench.ingest.schema import Gap, RunLog, RunMeta, StreamQuality, require_no_gaps, validate_run

__all__ = [
    "FORMATS",
    "Gap",
    "RunLog",
    "RunMeta",
    "StreamQuality",
    "from_simulated",
    "join_accel",
    "read_run",
    "require_no_gaps",
    "validate_run",
    "write_run",
]
