"""Pipeline steps of the ingest stage (see ``pipelines/README.md``)."""

from __future__ import annotations

from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param

_PROFILE_DOC = "a built-in log profile (klipper_accel, klipper_psd, daq_impact, frf_table, frf_mag_phase, cnc_trace) for a table another tool wrote; default: recognized from the content (docs/profiles.md)"
_PROFILE_FILE_DOC = "a profile TOML file for a table another tool wrote (docs/profiles.md); instead of profile"


def _profile(profile, profile_file):
    if profile is not None and profile_file is not None:
        from workbench.errors import PipelineError

        raise PipelineError(f"give profile ({profile}) or profile_file ({profile_file}), not both")
    return profile_file if profile_file is not None else profile


@step(
    produces="run_log",
    inputs={
        "path": Input("file", "the run log: MCAP, CSV or Parquet (recognized by content), or a servo trace another tool wrote (read through a profile)"),
        "accel": Input("file", "a separate accelerometer log to join (Klipper CSV or an .accel table)", optional=True),
        "profile_file": Input("file", _PROFILE_FILE_DOC, optional=True),
    },
    params={
        "salvage": Param("bool", "keep the readable prefix of a truncated or damaged MCAP file (and say what was lost)", default=False),
        "profile": Param("str", _PROFILE_DOC, optional=True),
    },
)
def run_log(path, accel=None, profile_file=None, *, salvage, profile=None):
    """A run log read and validated (units converted to the internal ones)."""
    from workbench.ingest import read_run

    return read_run(path, accel=accel, salvage=salvage, profile=_profile(profile, profile_file))


@step(
    produces="foreign_log",
    inputs={
        "path": Input("file", "a table another tool wrote: Klipper accelerometer CSV or PSD table, DAQ export, FRF table, CNC controller trace, ..."),
        "profile_file": Input("file", _PROFILE_FILE_DOC, optional=True),
    },
    params={"profile": Param("str", _PROFILE_DOC, optional=True)},
)
def foreign_log(path, profile_file=None, *, profile=None):
    """A table another tool wrote, read through a profile: mapped channels, kept columns, measured sampling, its sha256."""
    from workbench.ingest.foreign import read_foreign

    return read_foreign(path, _profile(profile, profile_file))
