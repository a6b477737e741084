"""Test signals for the simulated machine, and whole runs assembled from batches.

- :func:`frf_test_command`: the swept-sine identification test of ``[frf_test]`` for one axis.
- :func:`simulate_run`: feed a command sequence (all axes) to a :class:`SimulatedMachine`, in one
  call or batch by batch as a closed loop would, and collect a :class:`SimulatedRun`.
- :func:`frf_test_run`: both together — the FRF test of one axis, the other axes held at rest.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from workbench.errors import SimulationInputError
from workbench.machine.simulator import MachineBatch, Parts, SimulatedMachine
from workbench.machine.spec import MachineSpec


@dataclass(frozen=True)
class FrfTestCommand:
    """The swept-sine test signal of one axis, on the controller grid.

    Attributes
    ----------
    t_s : (N,) controller time, ``k Ts`` (s).
    x_c : (N,) position command (mm), held per period.
    accel_mm_s2 : (N,) the designed acceleration ``A w(t) sin(phi(t))`` at ``t_s`` (mm/s²).
    f_hz : (N,) instantaneous frequency of the chirp (Hz).
    """

    axis: str
    t_s: np.ndarray
    x_c: np.ndarray
    accel_mm_s2: np.ndarray
    f_hz: np.ndarray


def frf_test_command(spec: MachineSpec, axis: str, *, duration_s: float | None = None) -> FrfTestCommand:
    """Logarithmic chirp of acceleration from ``f_start_hz`` to ``f_stop_hz``, integrated to position.

    The acceleration is ``a(t) = A w(t) sin(phi(t))`` with ``phi(t) = 2 pi f0 T / ln(f1/f0) (e^(t ln(f1/f0)/T) - 1)``,
    ``A = accel_amplitude_m_s2`` and ``w`` a raised-cosine fade over two periods of ``f0`` at the start
    and the end. It is integrated twice analytically to leading order,
    ``x_c(t) = -A w(t) sin(phi(t)) / omega(t)^2`` with ``omega = phi'``, which keeps the position
    bounded (``<= A / omega0^2``) and starting and ending at rest, where a numerical double
    integral would drift; the acceleration of ``x_c`` differs from ``a`` by terms of relative size
    ``omega' / omega^2`` (< 1 % here). Identification should use the acceleration measured from
    ``x_c`` (or the commanded positions), not ``accel_mm_s2``.
    """
    if axis not in spec.axes:
        raise SimulationInputError(f"axis {axis!r} not in machine {spec.name!r} (axes: {', '.join(spec.axes)})")
    frf = spec.frf_test
    duration = frf.duration_s if duration_s is None else float(duration_s)
    if not (duration > 0 and math.isfinite(duration)):
        raise SimulationInputError(f"duration_s: expected a positive number, found {duration_s}")
    from workbench.machine.spec import MAX_TEST_S

    if duration > MAX_TEST_S:
        raise SimulationInputError(f"duration_s: {duration:g} s is longer than the longest test, {MAX_TEST_S:g} s (four hours: its samples are held in memory)")
    ts = spec.ts
    n = int(round(duration / ts))
    t = np.arange(n) * ts
    f0, f1 = frf.f_start_hz, frf.f_stop_hz
    rate = math.log(f1 / f0) / duration
    phi = 2 * math.pi * f0 / rate * np.expm1(rate * t)
    omega = 2 * math.pi * f0 * np.exp(rate * t)
    fade = min(2.0 / f0, duration / 4)
    w = np.ones(n)
    head = t < fade
    w[head] = 0.5 - 0.5 * np.cos(math.pi * t[head] / fade)
    tail = t > duration - fade
    w[tail] = 0.5 - 0.5 * np.cos(math.pi * (duration - t[tail]) / fade)
    amp_mm_s2 = frf.accel_amplitude_m_s2 * 1e3
    accel = amp_mm_s2 * w * np.sin(phi)
    return FrfTestCommand(axis=axis, t_s=t, x_c=-accel / omega**2, accel_mm_s2=accel, f_hz=omega / (2 * math.pi))


@dataclass
class SimulatedRun:
    """A whole simulated run: the concatenation of the machine's batches plus its commands.

    Attributes as :class:`~workbench.machine.simulator.MachineBatch` (concatenated), plus
    ``command_mm`` (axis -> (N,)), the machine and the settings the run was made with.
    """

    machine: MachineSpec
    parts: Parts
    scenario: str
    seed: int
    t_s: np.ndarray
    command_mm: dict[str, np.ndarray]
    encoder_mm: dict[str, np.ndarray]
    position_mm: dict[str, np.ndarray]
    accel_t_dev_s: np.ndarray
    accel_t_s: np.ndarray
    accel_m_s2: dict[str, np.ndarray]
    wall_s: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return self.t_s.size * self.machine.ts

    @classmethod
    def from_batches(cls, machine: SimulatedMachine, commands: Mapping[str, np.ndarray], batches: list[MachineBatch], wall_s: float):
        def cat(get):
            parts = [get(b) for b in batches]
            return np.concatenate(parts) if parts else np.zeros(0)

        axes = machine.axes
        return cls(
            machine=machine.spec,
            parts=machine.parts,
            scenario=machine.scenario,
            seed=machine.seed,
            t_s=cat(lambda b: b.t_s),
            command_mm={a: np.asarray(commands[a], dtype=float).copy() for a in axes},
            encoder_mm={a: cat(lambda b, a=a: b.encoder_mm[a]) for a in axes},
            position_mm={a: cat(lambda b, a=a: b.position_mm[a]) for a in axes},
            accel_t_dev_s=cat(lambda b: b.accel_t_dev_s),
            accel_t_s=cat(lambda b: b.accel_t_s),
            accel_m_s2={a: cat(lambda b, a=a: b.accel_m_s2[a]) for a in axes},
            wall_s=wall_s,
        )


def simulate_run(
    spec: MachineSpec,
    commands_mm: Mapping[str, np.ndarray],
    *,
    parts: Parts | None = None,
    scenario: str = "air",
    seed: int = 0,
    batch_size: int | None = None,
    initial_command_mm: Mapping[str, float] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SimulatedRun:
    """Run a command sequence (axis -> (N,) positions in mm, one per control period) on the machine.

    ``batch_size=None`` feeds it in one call; an integer feeds it in batches of that many samples,
    as a closed loop does (the samples are the same either way). The machine starts at rest under
    ``initial_command_mm`` (default: the first command of each axis). ``progress(done, total)`` is
    called after each batch.
    """
    arrays = {a: np.asarray(v, dtype=float) for a, v in commands_mm.items()}
    if initial_command_mm is None:
        initial_command_mm = {a: float(v[0]) for a, v in arrays.items() if v.size and np.isfinite(v[0])}
    machine = SimulatedMachine(spec, parts=parts or Parts(), scenario=scenario, seed=seed, initial_command_mm=initial_command_mm)
    n = machine._check_commands(arrays)[machine.axes[0]].size
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise SimulationInputError(f"batch_size: expected a positive integer, found {batch_size!r}")
    step = n if batch_size is None else batch_size
    t0 = time.perf_counter()
    batches = []
    for start in range(0, n, max(step, 1)):
        batches.append(machine.step({a: v[start : start + step] for a, v in arrays.items()}))
        if progress is not None:
            progress(min(start + step, n), n)
    return SimulatedRun.from_batches(machine, arrays, batches, time.perf_counter() - t0)


def frf_test_run(
    spec: MachineSpec,
    axis: str,
    *,
    parts: Parts | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    batch_size: int | None = None,
) -> tuple[FrfTestCommand, SimulatedRun]:
    """The swept-sine FRF test of ``axis`` (air cutting); the other axes are held at 0 mm."""
    test = frf_test_command(spec, axis, duration_s=duration_s)
    commands = {a: (test.x_c if a == axis else np.zeros_like(test.x_c)) for a in spec.axes}
    run = simulate_run(spec, commands, parts=parts, scenario="air", seed=seed, batch_size=batch_size)
    run.meta["frf_test_axis"] = axis
    return test, run
