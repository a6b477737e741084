"""Typed errors of the workbench.

Every error a user can cause (a bad file, a bad setting) is a :class:`WorkbenchError`; the CLI
prints its message as one line and exits with status 2. Messages say what was expected, what
was found, and where (file, key, channel, sample).
"""

from __future__ import annotations


class WorkbenchError(Exception):
    """Base class of the errors a user can cause and fix."""


class MachineFileError(WorkbenchError, ValueError):
    """A machine file is missing, not valid TOML, or breaks the schema.

    The message names the file and the key, e.g.
    ``reference_machine.toml: axis.x.lag_tau_s: expected a number >= 0, found -0.003``.
    """


class SimulationInputError(WorkbenchError, ValueError):
    """A command sequence or setting given to the simulated machine is unusable."""


class LogError(WorkbenchError, ValueError):
    """A run log cannot be read or used as it is. Messages name the file, the channel and the place."""


class LogFormatError(LogError):
    """The file is not in a format the workbench reads (not MCAP, not a known CSV/Parquet layout)."""


class CorruptLogError(LogError):
    """A run log is truncated or damaged (an MCAP file, or a CSV/Parquet table held to its integrity record).

    ``messages_read`` is how many messages were readable before the damage; reading again with
    ``salvage=True`` (CLI ``--salvage``) keeps that valid prefix (MCAP only: a damaged table is refused).
    """

    def __init__(self, message: str, *, messages_read: int = 0):
        super().__init__(message)
        self.messages_read = messages_read


class LogSchemaError(LogError):
    """A required channel or metadata key is missing, or a unit is unknown or of the wrong kind."""


class LogDataError(LogError):
    """The samples are unusable: NaN/inf, time stamps that go backwards or repeat, a wrong period, jitter."""


class GapError(LogDataError):
    """A log has a gap longer than a step (e.g. identification) allows."""


class ClockAlignmentError(LogError):
    """The accelerometer clock cannot be aligned to the controller clock (too little motion, no overlap)."""


class OutputError(WorkbenchError, ValueError):
    """An output cannot be written (exists without --force, unknown format, unwritable place)."""


class IdentificationError(WorkbenchError, ValueError):
    """The data or the settings do not allow an identification: no excitation on the axis, coherence
    too low in the band, a log too short, orders that cannot be fitted, no accelerometer stream."""


class ModelFileError(WorkbenchError, ValueError):
    """An axis-model file (``workbench identify --out``) is missing, not JSON, or breaks its schema."""


class PipelineError(WorkbenchError, ValueError):
    """A pipeline file or a ``--set`` override is invalid: not TOML, an unknown step or key, a wrong
    type, a missing input file, a cycle. Messages name the file and the key, e.g.
    ``identify.toml: steps.model_x.params.orders: expected a list of 2 integers, found [3]``."""


class StepFailed(PipelineError):
    """A step raised while the pipeline ran; ``step`` is its name in the pipeline. Nothing was written."""

    def __init__(self, message: str, *, step: str, internal: bool = False):
        super().__init__(message)
        self.step = step
        self.internal = internal


class TwinError(WorkbenchError, ValueError):
    """The digital twin cannot be built or used as asked: bad hyperparameters, an unfitted model,
    inputs of the wrong shape or with NaN, internal-model frequencies outside (0, π/Ts)."""


class FeedrateError(WorkbenchError, ValueError):
    """Settings the feedrate optimization cannot work with."""


class PlantError(FeedrateError):
    """A plant cannot run what the closed loop asks of it: a recorded run replayed under commands
    it did not record, or past its end."""
