"""What the closed loop drives: a plant behind a small interface (issue 18).

The loop (:class:`~workbench.feedrate.closed_loop.ClosedLoop`) never builds a machine: it is given
a :class:`Plant`, something that takes one window of position commands per axis and returns the
encoder positions the axes reached. :class:`SimulatedPlant` is the simulated machine
(:class:`~workbench.machine.SimulatedMachine`); :class:`ReplayPlant` a recorded run, replayed
under the commands it recorded; a real controller would be another implementation of the same
three members.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from workbench.errors import PlantError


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


def _is_number(v) -> bool:
    """A finite real number (not a bool, a string or None)."""
    return not isinstance(v, bool) and isinstance(v, (int, float, np.floating, np.integer)) and bool(np.isfinite(v))


class ReplayPlant:
    """A recorded run as a :class:`Plant`: each batch of commands is held to the recorded ones and
    answered with the recorded encoder positions of the same samples.

    ``commands_mm``, ``encoder_mm``: axis -> (N,) mm on the control grid (``ts`` s), as a run
    records them (:meth:`from_run`: a :class:`~workbench.feedrate.closed_loop.RunRecord`'s ``x_c``
    and ``x_enc``), copied (the caller's arrays are never touched, nor the copies by what
    :meth:`step` returns). A closed loop given the same inputs replays the run to the bit, without
    the machine; a loop whose commands differ from the recorded ones by more than ``atol_mm``
    (other settings, another model) stops with a :class:`~workbench.errors.PlantError` that names
    the sample and the axis: what the machine would have done under other commands was not
    recorded. ``reset`` starts the replay again from the first sample (the held commands it is
    given are not checked: a run's rest command is not in its record).
    """

    def __init__(self, commands_mm: Mapping[str, np.ndarray], encoder_mm: Mapping[str, np.ndarray], *, ts: float, atol_mm: float = 1e-9, name: str = "the recorded run"):
        if not (_is_number(ts) and ts > 0):
            raise PlantError(f"{name}: ts: expected a positive sample period (s), found {ts!r}")
        if not (_is_number(atol_mm) and atol_mm >= 0):
            raise PlantError(f"{name}: atol_mm: expected a tolerance >= 0 mm, found {atol_mm!r}")
        if not commands_mm or not encoder_mm:
            raise PlantError(f"{name}: no axes (commands for {sorted(commands_mm)}, encoders for {sorted(encoder_mm)})")
        if set(commands_mm) != set(encoder_mm):
            raise PlantError(f"{name}: expected the same axes for the commands and the encoders, found {sorted(commands_mm)} and {sorted(encoder_mm)}")
        self.name, self.ts, self.atol_mm = name, float(ts), float(atol_mm)
        self._commands, self._encoders = {}, {}
        n = None
        for a in commands_mm:
            for kind, v, into in (("commands", commands_mm[a], self._commands), ("encoder positions", encoder_mm[a], self._encoders)):
                arr = np.array(v, dtype=float)  # a copy: the recording stays as it was given
                if arr.ndim != 1 or arr.size == 0 or (n is not None and arr.size != n):
                    raise PlantError(f"{name}: axis {a} {kind}: expected a 1-D array of {n if n is not None else 'one or more'} samples, found shape {arr.shape}")
                if not np.isfinite(arr).all():
                    raise PlantError(f"{name}: axis {a} {kind}: non-finite sample at {int(np.argmin(np.isfinite(arr)))}")
                n = arr.size
                arr.flags.writeable = False
                into[a] = arr
        self.samples = int(n)
        self._k = 0

    @classmethod
    def from_run(cls, run, *, ts: float | None = None, atol_mm: float = 1e-9) -> ReplayPlant:
        """The replay of a closed-loop run (its commands ``x_c`` and encoders ``x_enc``, (N, 2) mm,
        axes x, y); ``ts``: the run's own (``t_s``) unless given, and then held to it."""
        t = np.asarray(run.t_s, dtype=float)
        own = float(t[1] - t[0]) if t.size > 1 else None
        if ts is None:
            if own is None:
                raise PlantError(f"the recorded {run.method} run: its sample period cannot be read off {t.size} sample(s); give ts")
            ts = own
        elif own is not None and not np.isclose(ts, own, rtol=1e-9, atol=0.0):
            raise PlantError(f"the recorded {run.method} run: ts {ts!r} s, but the run was recorded every {own:g} s")
        return cls({a: run.x_c[:, i] for i, a in enumerate("xy")}, {a: run.x_enc[:, i] for i, a in enumerate("xy")}, ts=ts, atol_mm=atol_mm, name=f"the recorded {run.method} run")

    def reset(self, commands_mm: Mapping[str, float]) -> None:
        if set(commands_mm) != set(self._commands):
            raise PlantError(f"{self.name}: reset with axes {sorted(commands_mm)}, recorded {sorted(self._commands)}")
        self._k = 0

    def step(self, commands_mm: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]:
        if set(commands_mm) != set(self._commands):
            raise PlantError(f"{self.name}: commands for axes {sorted(commands_mm)}, recorded {sorted(self._commands)}")
        k = self._k
        batch = {a: np.asarray(v, dtype=float) for a, v in commands_mm.items()}
        first = next(iter(batch))
        n = batch[first].size
        for a, c in batch.items():  # one 1-D batch of the same length per axis, before any comparison
            if c.ndim != 1 or c.size != n:
                raise PlantError(f"{self.name}: axis {a}: expected a 1-D batch of {n} commands (as axis {first}), found shape {c.shape}")
        if k + n > self.samples:
            raise PlantError(f"{self.name}: it has {self.samples} samples (0 to {self.samples - 1}); the loop asked for samples {k} to {k + n - 1}")
        for a, c in batch.items():
            rec = self._commands[a][k: k + n]
            off = ~(np.abs(c - rec) <= self.atol_mm)  # NaN commands differ too
            if off.any():
                i = int(np.argmax(off))
                raise PlantError(f"{self.name}: the commands differ from the recorded ones at sample {k + i} (axis {a}: {c[i]:.9g} mm against {rec[i]:.9g} mm, "
                                 f"{c[i] - rec[i]:+.3g} mm off, beyond {self.atol_mm:g} mm): what the machine did under other commands was not recorded")  # fmt: skip
        self._k = k + n
        return {a: self._encoders[a][k: k + n].copy() for a in batch}
