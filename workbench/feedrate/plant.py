"""What the closed loop drives: a plant behind a small interface (issue 18).

The loop (:class:`~workbench.feedrate.closed_loop.ClosedLoop`) never builds a machine: it is given
a :class:`Plant`, something that takes one window of position commands per axis and returns the
encoder positions the axes reached. :class:`SimulatedPlant` is the simulated machine
(:class:`~workbench.machine.SimulatedMachine`); a real controller, or a recorded run replayed
under the same commands, is another implementation of the same three members.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Plant(Protocol):
    """The closed loop's view of a machine (units: mm, s).

    ``ts``: the control period; ``reset(commands)``: at rest under these held commands (axis ->
    mm); ``step(commands)``: run a batch of commands (axis -> (N,) mm, one per period, held over
    it) and return the encoder positions at the batch's control instants (axis -> (N,) mm; sample
    ``k`` reflects commands up to ``k - 1``, as in ``docs/develop.md``'s time convention).
    """

    ts: float

    def reset(self, commands_mm: Mapping[str, float]) -> None: ...

    def step(self, commands_mm: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]: ...


class SimulatedPlant:
    """The simulated machine as a :class:`Plant`; ``last`` is the last batch with every sensor.

    ``seed`` is the run's: its accelerometer noise and, with ``vary`` (the default), the conditions
    a real run does not control (the spindle's angle at the start, the encoders' grating offsets:
    :func:`workbench.machine.run_conditions`), so runs on different seeds differ as runs on a real
    machine do; ``vary = False``: the machine file's phases as written, gratings at 0.
    """

    def __init__(self, spec, *, scenario: str, seed: int = 0, parts=None, vary: bool = True):
        from workbench.machine import Parts, SimulatedMachine, run_conditions

        conditions = run_conditions(spec, seed) if vary else {}
        self.machine = SimulatedMachine(spec, parts=parts or Parts(), scenario=scenario, seed=seed, **conditions)
        self.ts = spec.ts
        self.last = None

    def reset(self, commands_mm: Mapping[str, float]) -> None:
        self.machine.reset(dict(commands_mm))

    def step(self, commands_mm: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]:
        self.last = self.machine.step(commands_mm)
        return self.last.encoder_mm
