"""Pipeline steps of the ingest stage (see ``pipelines/README.md``)."""

from __future__ import annotations

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param


@step(
    produces="run_log",
    inputs={
        "path": Input("file", "the run log: MCAP, CSV or Parquet (recognized by content)"),
        "accel": Input("file", "a separate accelerometer log to join (Klipper CSV or an .accel table)", optional=True),
    },
    params={
        "salvage": Param("bool", "keep the readable prefix of a truncated or damaged MCAP file (and say what was lost)", default=False),
    },
)
def run_log(path, accel=None, *, salvage):
    """A run log read and validated (units converted to the internal ones)."""
    from workbench.ingest import read_run

    return read_run(path, accel=accel, salvage=salvage)
