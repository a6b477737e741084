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
