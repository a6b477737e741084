"""Test signals for the simulated machine, and whole runs assembled from batches.

- :func:`frf_test_command`: the identification test of ``[frf_test]`` for one axis: the seed's plain
  chirp (:func:`chirp_command`) or the chirp riding on a feed (:func:`feed_chirp_command`).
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
from workbench.machine.spec import FrfTestSpec, MachineSpec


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
    design: str = "chirp"
    windows: tuple[tuple[int, int], ...] = ()

    @property
    def log_extra(self) -> dict[str, str]:
        """What a run log of this test records about it (``RunMeta.extra``): the design and, for a
        feed-chirp, its analysis windows as controller-sample ranges ``k0:k1`` (end excluded)."""
        out = {"frf_design": self.design}
        if self.windows:
            out["frf_windows"] = ",".join(f"{a}:{b}" for a, b in self.windows)
        return out


def frf_test_command(spec: MachineSpec, axis: str, *, duration_s: float | None = None, test: FrfTestSpec | None = None) -> FrfTestCommand:
    """The identification test of ``axis``: ``test`` (default the machine file's ``[frf_test]``) of
    ``duration_s`` (default the test's). The plain chirp (:func:`chirp_command`) or the feed-chirp
    (:func:`feed_chirp_command`), as ``test.design`` says."""
    if axis not in spec.axes:
        raise SimulationInputError(f"axis {axis!r} not in machine {spec.name!r} (axes: {', '.join(spec.axes)})")
    test = spec.frf_test if test is None else test
    duration = test.duration_s if duration_s is None else float(duration_s)
    if not (duration > 0 and math.isfinite(duration)):
        raise SimulationInputError(f"duration_s: expected a positive number, found {duration_s}")
    from workbench.machine.spec import MAX_TEST_S

    if duration > MAX_TEST_S:
        raise SimulationInputError(f"duration_s: {duration:g} s is longer than the longest test, {MAX_TEST_S:g} s (four hours: its samples are held in memory)")
    for key, what in test.problems(duration):
        raise SimulationInputError(f"frf_test.{key}: {what}")
    if test.design == "feed-chirp":
        return feed_chirp_command(spec, axis, test, duration)
    return chirp_command(spec, axis, test, duration)


def chirp_command(spec: MachineSpec, axis: str, test: FrfTestSpec, duration: float) -> FrfTestCommand:
    """The seed's test: a logarithmic chirp of acceleration from ``f_start_hz`` to ``f_stop_hz``, integrated to position.

    The acceleration is ``a(t) = A w(t) sin(phi(t))`` with ``phi(t) = 2 pi f0 T / ln(f1/f0) (e^(t ln(f1/f0)/T) - 1)``,
    ``A = accel_amplitude_m_s2`` and ``w`` a raised-cosine fade over two periods of ``f0`` at the start
    and the end. It is integrated twice analytically to leading order,
    ``x_c(t) = -A w(t) sin(phi(t)) / omega(t)^2`` with ``omega = phi'``, which keeps the position
    bounded (``<= A / omega0^2``) and starting and ending at rest, where a numerical double
    integral would drift; the acceleration of ``x_c`` differs from ``a`` by terms of relative size
    ``omega' / omega^2`` (< 1 % here). Identification should use the acceleration measured from
    ``x_c`` (or the commanded positions), not ``accel_mm_s2``.
    """
    frf = test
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


def _raised_cosine(v_from: float, v_to: float, n: int) -> np.ndarray:
    """``n`` velocities going from ``v_from`` to ``v_to`` along a raised cosine (the last one is ``v_to``)."""
    x = (np.arange(n) + 1) / n
    return v_from + (v_to - v_from) * 0.5 * (1 - np.cos(math.pi * x))


def feed_chirp_command(spec: MachineSpec, axis: str, test: FrfTestSpec, duration: float) -> FrfTestCommand:
    """The chirp riding on a feed, back and forth in strokes (``design = "feed-chirp"``, see :class:`FrfTestSpec`).

    Layout, one stroke after another (``F = feed_mm_s``, windows marked ``|...|``)::

        ramp 0 -> +F, settle | sweep piece 1, settle | turn +F -> -F, settle | piece 2, settle | turn ... | ramp -> 0, rest

    The ramps and turnarounds are raised cosines of ``turn_s``. The sweep's frequency runs from
    ``f_start_hz`` to ``f_stop_hz`` over the pieces together, with ``df/dt`` proportional to
    ``sqrt(f)`` (``f(tau) = (sqrt(f0) + (sqrt(f1) - sqrt(f0)) tau / T)^2``: between the log sweep,
    which spends as long on each octave and starves the high band where an axis responds least, and
    the linear sweep, which starves the low band); each piece also covers half a second of its
    neighbours' range, so that every frequency is swept at full amplitude once, not only inside a fade.
    Inside a piece the acceleration is ``A(f) w(t) sin(phi)`` with ``A = min(accel_amplitude,
    chirp_velocity omega)`` and a raised-cosine fade ``w`` of ``min(0.5 s, piece / 4)``, added to the
    feed's position as ``-A w sin(phi) / omega^2`` (bounded, as :func:`chirp_command`).
    """
    ts = spec.ts
    f0, f1 = test.f_start_hz, test.f_stop_hz
    feed, turn_n = test.feed_mm_s, int(round(test.turn_s / ts))
    n_strokes = test.strokes(duration)
    n_pre, n_chirp, n_post = (int(round(v / ts)) for v in (test.pre_settle_s, test.chirp_per_stroke_s, test.settle_s))
    n_win = n_pre + n_chirp + n_post
    t_chirp = n_chirp * ts
    total = n_strokes * t_chirp
    fade = min(0.5, t_chirp / 4)
    a, b = math.sqrt(f0), (math.sqrt(f1) - math.sqrt(f0)) / total

    def f_of(tau):  # the sweep's frequency at sweep time tau (Hz)
        return (a + b * tau) ** 2

    def F_of(tau):  # its integral (cycles)
        return ((a + b * tau) ** 3 - a**3) / (3 * b)

    amp_cap = test.accel_amplitude_m_s2 * 1e3
    v_parts, x_parts, acc_parts, f_parts, windows = [], [], [], [], []
    k = 0
    x = 0.0
    direction = 1.0
    for i in range(n_strokes):
        v = _raised_cosine(0.0 if i == 0 else -direction * feed, direction * feed, turn_n)
        pos = x + np.cumsum(v) * ts
        x_parts.append(pos)
        acc_parts.append(np.gradient(v, ts))
        f_parts.append(np.full(turn_n, np.nan))
        x = float(pos[-1])
        k += turn_n
        # the window: constant feed, the piece of the sweep inside it
        tw = (np.arange(n_win) + 1) * ts
        base = x + direction * feed * tw
        local = np.arange(n_chirp) * ts
        tau_a = max(0.0, i * t_chirp - fade)
        tau_b = min(total, (i + 1) * t_chirp + fade)
        tau = tau_a + (tau_b - tau_a) * local / t_chirp
        f_loc = f_of(tau)
        phase = 2 * math.pi * (t_chirp / (tau_b - tau_a)) * (F_of(tau) - F_of(tau_a))
        omega = 2 * math.pi * f_loc
        w = np.ones(n_chirp)
        head = local < fade
        w[head] = 0.5 - 0.5 * np.cos(math.pi * local[head] / fade)
        tail = local > t_chirp - fade
        w[tail] = 0.5 - 0.5 * np.cos(math.pi * (t_chirp - local[tail]) / fade)
        accel = np.minimum(amp_cap, test.chirp_velocity_mm_s * omega) * w * np.sin(phase)
        wiggle = np.zeros(n_win)
        wiggle[n_pre : n_pre + n_chirp] = -accel / omega**2
        acc_w = np.zeros(n_win)
        acc_w[n_pre : n_pre + n_chirp] = accel
        f_w = np.full(n_win, np.nan)
        f_w[n_pre : n_pre + n_chirp] = f_loc
        x_parts.append(base + wiggle)
        acc_parts.append(acc_w)
        f_parts.append(f_w)
        windows.append((k + n_pre, k + n_win))  # from the piece's start: the turnaround's ringing has had pre_settle_s to die out
        k += n_win
        x = float(base[-1])
        direction = -direction
    v = _raised_cosine(-direction * feed, 0.0, turn_n)
    pos = x + np.cumsum(v) * ts
    n_rest = int(round(0.5 / ts))
    x_parts += [pos, np.full(n_rest, pos[-1])]
    acc_parts += [np.gradient(v, ts), np.zeros(n_rest)]
    f_parts += [np.full(turn_n, np.nan), np.full(n_rest, np.nan)]
    x_c = np.concatenate([[0.0], *x_parts])
    acc = np.concatenate([[0.0], *acc_parts])
    f_hz = np.concatenate([[np.nan], *f_parts])
    windows = tuple((a0 + 1, b0 + 1) for a0, b0 in windows)  # the leading sample at rest
    return FrfTestCommand(axis=axis, t_s=np.arange(x_c.size) * ts, x_c=x_c, accel_mm_s2=acc, f_hz=f_hz, design="feed-chirp", windows=windows)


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
    test: FrfTestSpec | None = None,
) -> tuple[FrfTestCommand, SimulatedRun]:
    """The identification test of ``axis`` (air cutting; ``test`` default: the machine file's
    ``[frf_test]``); the other axes are held at 0 mm. ``run.meta`` holds the test's ``log_extra``."""
    test = frf_test_command(spec, axis, duration_s=duration_s, test=test)
    commands = {a: (test.x_c if a == axis else np.zeros_like(test.x_c)) for a in spec.axes}
    run = simulate_run(spec, commands, parts=parts, scenario="air", seed=seed, batch_size=batch_size)
    run.meta["frf_test_axis"] = axis
    run.meta.update(test.log_extra)
    return test, run
