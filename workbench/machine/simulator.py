"""The simulated machine: both axes, their disturbances and sensors, fed batch by batch.

Data flow of one :meth:`SimulatedMachine.step` (``N`` commands per axis, mm, one per control
period ``Ts``, held over ``[k Ts, (k+1) Ts)`` — zero-order hold)::

    commands x_c ──► modal dynamics (exact ZOH recursion) ──► position y(t), velocity, acceleration
                         │                                       │
                         │   friction  -c tanh(v/v0) ─► 0.2/(1-0.8 z^-1) ─┤  (position error, at Ts)
                         │   cutting   static -s v/30 + (F/30) Σ a_k sin(k Ω t + φ_k)   (machining)
                         ▼                                       ▼
               accelerometer (own clock, 2 kHz)          encoders at k Ts, quantized

All state is carried between calls, so feeding a command sequence in one call or in batches of
any length gives the same samples (to round-off).

Sensor models
-------------
- **Encoders**: the actual position at the control instants ``t = k Ts``, rounded to
  ``encoder.resolution_mm``.
- **Accelerometer**: one acquisition device for all axes with its own clock. Sample ``i`` is
  stamped ``t_dev = i / sample_rate_hz`` in device time, the instant ``c_i`` in controller time
  through ``t_dev = clock_offset_s + (1 + clock_drift_ppm 1e-6) t``. It reports the acceleration
  averaged with the triangle kernel of half-width ``h`` (one sample period) centred on ``c_i``,
  which is exactly the second difference of the actual position,
  ``(y(c_{i+1}) - 2 y(c_i) + y(c_{i-1})) / h^2`` — a two-stage integrating (sinc², CIC-2) front
  end: zero phase, gain ``sinc^2(f h)`` (-3 % at 200 Hz), aliasing suppressed to second order.
  A point sample, or a single-stage mean, would not do: with position commands held per period
  the velocity of an axis of relative degree 1 (Eq. 16 alone) jumps at each command step, and its
  impulsive acceleration would alias into the low band (by ``C B h / 2``: 12 % on x, 127 % on y).
  Output in m/s², plus ``bias_m_s2`` and white Gaussian noise of RMS ``noise_rms_m_s2`` (one
  seeded stream per axis).

Disturbances
------------
Friction, the static deflection and the path speed ``F`` use the axis velocity over the last
control period, ``v_k = (y_k - y_{k-1}) / Ts`` (dynamics only; what a controller would measure).
Not the instantaneous velocity: for an axis of relative degree 1 that is a 500 Hz sawtooth around
the mean (it jumps by ``C B * (u_k - u_{k-1})`` at each step). Between control instants ``v``, ``F``
and the friction error are interpolated linearly; the spindle harmonics and the axis dynamics are
evaluated exactly at the accelerometer's instants.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy.signal import lfilter

from workbench.errors import SimulationInputError
from workbench.machine.dynamics import ModalAxis, build_axis
from workbench.machine.spec import MachineSpec

#: Discrete low-pass the Coulomb friction error passes through, ``b / (1 - a z^-1)`` at Ts
#: (from the comment of ``[axis.*]`` in the reference machine file).
FRICTION_LOWPASS_B = 0.2
FRICTION_LOWPASS_A = 0.8

SCENARIOS = ("air", "machining")


@dataclass(frozen=True)
class Parts:
    """Switches for every non-nominal part of the simulated machine (all on by default).

    With all of them off (:meth:`nominal_only`) the encoders follow seed Eq. 16 exactly.
    ``cutting`` acts only in a ``"machining"`` run.
    """

    mode: bool = True
    lag: bool = True
    friction: bool = True
    cutting: bool = True
    accel_noise: bool = True
    accel_bias: bool = True
    clock_error: bool = True
    quantization: bool = True

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def nominal_only(cls) -> Parts:
        """Every non-nominal part off: nominal dynamics, ideal sensors, no disturbance."""
        return cls(**{name: False for name in cls.names()})

    def without(self, *names: str) -> Parts:
        """A copy with the named parts switched off. Raises ``ValueError`` for an unknown name."""
        unknown = [n for n in names if n not in self.names()]
        if unknown:
            raise SimulationInputError(f"unknown machine part {unknown[0]!r}; known parts: {', '.join(self.names())}")
        return replace(self, **{n: False for n in names})

    def enabled(self) -> tuple[str, ...]:
        return tuple(n for n in self.names() if getattr(self, n))


@dataclass
class MachineBatch:
    """What one :meth:`SimulatedMachine.step` returns.

    Shapes: ``N`` control samples, ``M`` accelerometer samples (``M`` is about ``N * rate * Ts``
    and varies by one between batches).

    Attributes
    ----------
    t_s : (N,) controller time of the encoder samples, ``k Ts`` (s).
    encoder_mm : axis -> (N,) encoder readings (mm), quantized unless switched off.
    position_mm : axis -> (N,) actual position at ``k Ts`` without quantization (mm): the truth.
    accel_t_dev_s : (M,) accelerometer time stamps, device clock (s).
    accel_t_s : (M,) the same instants in controller time (s): the truth behind the clock error.
    accel_m_s2 : axis -> (M,) accelerometer readings (m/s²), with bias and noise if switched on.
    """

    t_s: np.ndarray
    encoder_mm: dict[str, np.ndarray]
    position_mm: dict[str, np.ndarray]
    accel_t_dev_s: np.ndarray
    accel_t_s: np.ndarray
    accel_m_s2: dict[str, np.ndarray]


@dataclass
class _AxisState:
    xi: np.ndarray  # modal state at the next control instant
    y_prev: float  # axis position (dynamics only) at the last control instant of the previous batch
    friction_zi: np.ndarray  # state of the friction low-pass
    p_carry: np.ndarray = field(default_factory=lambda: np.zeros(0))  # positions at the last device instants (mm)


@dataclass
class _AccelState:
    j_next: int  # index of the next device sample instant to evaluate
    carried: int = 0  # how many of the last instants' positions the axes carry (0..2)


@dataclass
class _Clock:
    rate_hz: float
    offset_s: float
    scale: float  # t_dev = offset_s + scale * t

    def instant(self, j: np.ndarray) -> np.ndarray:
        """Controller time of device sample ``j`` (device time ``j / rate``)."""
        return (j / self.rate_hz - self.offset_s) / self.scale

    def first_instant(self) -> int:
        """Smallest device sample index at controller time >= 0."""
        j = math.ceil(self.offset_s * self.rate_hz)
        while self.instant(np.array([j - 1]))[0] >= 0:
            j -= 1
        while self.instant(np.array([j]))[0] < 0:
            j += 1
        return j


@dataclass
class SimulatedMachine:
    """The simulated feed drive of a machine file, stepped batch by batch.

    Parameters
    ----------
    spec : the validated machine file (:func:`workbench.machine.load_machine`).
    parts : which non-nominal parts are on (default: all).
    scenario : ``"air"`` (no cutting force) or ``"machining"``.
    seed : seed of the accelerometer noise (one stream per axis, spawned from it).
    initial_command_mm : axis -> command the machine rests at before the first step (default 0).

    Examples
    --------
    >>> m = SimulatedMachine(load_machine(), scenario="machining", seed=1)   # doctest: +SKIP
    >>> batch = m.step({"x": x_c[:30], "y": y_c[:30]})                          # doctest: +SKIP
    """

    spec: MachineSpec
    parts: Parts = field(default_factory=Parts)
    scenario: str = "air"
    seed: int = 0
    initial_command_mm: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise SimulationInputError(f"unknown scenario {self.scenario!r}; expected one of {', '.join(SCENARIOS)}")
        self.axes = tuple(self.spec.axes)
        self.ts = self.spec.ts
        self.models: dict[str, ModalAxis] = {
            a: build_axis(self.spec.axes[a], self.ts, mode=self.parts.mode, lag=self.parts.lag) for a in self.axes
        }
        acc = self.spec.accelerometer
        if self.parts.clock_error:
            self.clock = _Clock(acc.sample_rate_hz, acc.clock_offset_s, 1.0 + acc.clock_drift_ppm * 1e-6)
        else:
            self.clock = _Clock(acc.sample_rate_hz, 0.0, 1.0)
        self._cutting = self.parts.cutting and self.scenario == "machining"
        self._lifted: dict = {}
        self.reset(self.initial_command_mm)

    # ------------------------------------------------------------------------------------------
    def reset(self, initial_command_mm: Mapping[str, float] | None = None) -> None:
        """Back to rest at time 0 under the held command ``initial_command_mm`` (default 0 mm)."""
        init = dict(initial_command_mm or {})
        unknown = set(init) - set(self.axes)
        if unknown:
            raise SimulationInputError(f"initial_command_mm: unknown axis {sorted(unknown)[0]!r}; machine axes: {', '.join(self.axes)}")
        self.initial_command_mm = init
        self.k = 0  # index of the next control sample
        self._state = {}
        for a in self.axes:
            u0 = float(init.get(a, 0.0))
            if not math.isfinite(u0):
                raise SimulationInputError(f"initial_command_mm.{a}: expected a finite number, found {u0}")
            model = self.models[a]
            self._state[a] = _AxisState(xi=model.rest_state(u0), y_prev=model.dc_gain * u0, friction_zi=np.zeros(1))
        self._accel = _AccelState(j_next=self.clock.first_instant())
        seeds = np.random.SeedSequence(self.seed).spawn(len(self.axes))
        self._rng = {a: np.random.default_rng(s) for a, s in zip(self.axes, seeds)}

    @property
    def t_s(self) -> float:
        """Controller time of the next control sample (s)."""
        return self.k * self.ts

    # ------------------------------------------------------------------------------------------
    def step(self, commands_mm: Mapping[str, np.ndarray]) -> MachineBatch:
        """Run one batch of position commands (mm) for every axis; return the sensor data.

        ``commands_mm[axis]`` has shape ``(N,)``, the same ``N`` for all axes; command ``n`` is held
        over ``[(k + n) Ts, (k + n + 1) Ts)``. Returns the encoder samples at ``(k + n) Ts`` (each
        reflects the commands before it) and the accelerometer samples whose interval ends by
        ``(k + N) Ts``.
        """
        u = self._check_commands(commands_mm)
        n = next(iter(u.values())).size
        k0, ts = self.k, self.ts
        t_ctrl = (k0 + np.arange(n + 1)) * ts  # control instants k0 .. k0+N

        # -- dynamics at the control instants: modal state xi_k and position for k0..k0+N -----
        xi, y_dyn, v_mean = {}, {}, {}
        for a in self.axes:
            m, st = self.models[a], self._state[a]
            xi[a] = _modal_states(m, st.xi, u[a], self._lifted)  # (N+1, n)
            y_dyn[a] = np.real(xi[a] @ m.c_y)
            # axis velocity over the last control period (what friction and cutting see)
            v_mean[a] = np.diff(y_dyn[a], prepend=st.y_prev) / ts

        # -- position disturbances at the control instants -----------------------------------
        friction, friction_zf = {}, {}
        cut = {a: np.zeros(n + 1) for a in self.axes}
        for a in self.axes:
            ax = self.spec.axes[a]
            if self.parts.friction and ax.coulomb_mm > 0:
                f_in = -ax.coulomb_mm * np.tanh(v_mean[a] / ax.friction_v0_mm_s)
                friction[a], friction_zf[a] = _friction_lowpass(f_in, self._state[a].friction_zi, self._lifted)
            else:
                friction[a], friction_zf[a] = np.zeros(n + 1), self._state[a].friction_zi
        speed = np.sqrt(sum(v_mean[a] ** 2 for a in self.axes)) if self._cutting else None
        if self._cutting:
            for a in self.axes:
                cut[a] = self._cutting_position(a, t_ctrl, v_mean[a], speed)

        position = {a: y_dyn[a][:n] + friction[a][:n] + cut[a][:n] for a in self.axes}
        res = self.spec.encoder.resolution_mm
        encoder = {a: (np.round(p / res) * res if self.parts.quantization else p.copy()) for a, p in position.items()}

        # -- accelerometer --------------------------------------------------------------------
        acc_t_dev, acc_t, acc = self._accelerometer(k0, n, u, xi, friction, v_mean, speed)

        # -- carry the state ------------------------------------------------------------------
        for a in self.axes:
            st = self._state[a]
            st.xi = xi[a][n]
            st.y_prev = float(y_dyn[a][n - 1]) if n else st.y_prev
            st.friction_zi = np.asarray(friction_zf[a], dtype=float)
        self.k = k0 + n
        return MachineBatch(
            t_s=t_ctrl[:n].copy(),
            encoder_mm=encoder,
            position_mm=position,
            accel_t_dev_s=acc_t_dev,
            accel_t_s=acc_t,
            accel_m_s2=acc,
        )

    # ------------------------------------------------------------------------------------------
    def _check_commands(self, commands_mm: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not isinstance(commands_mm, Mapping):
            raise SimulationInputError("commands: expected a mapping axis -> array of positions (mm)")
        missing = [a for a in self.axes if a not in commands_mm]
        extra = [a for a in commands_mm if a not in self.axes]
        if missing or extra:
            what = f"missing axis {missing[0]!r}" if missing else f"unknown axis {extra[0]!r}"
            raise SimulationInputError(f"commands: {what}; the machine's axes are {', '.join(self.axes)}")
        out = {}
        for a in self.axes:
            arr = np.asarray(commands_mm[a], dtype=float)
            if arr.ndim != 1:
                raise SimulationInputError(f"commands[{a!r}]: expected a 1-D array, found shape {arr.shape}")
            if not np.isfinite(arr).all():
                bad = np.flatnonzero(~np.isfinite(arr))
                raise SimulationInputError(
                    f"commands[{a!r}]: non-finite value {arr[bad[0]]} at sample {self.k + bad[0]} (t = {(self.k + bad[0]) * self.ts:.4f} s)"
                )
            out[a] = arr
        sizes = {arr.size for arr in out.values()}
        if len(sizes) > 1:
            raise SimulationInputError(f"commands: axes have different lengths {', '.join(f'{a}={out[a].size}' for a in self.axes)}")
        return out

    def _cutting_position(self, a: str, t: np.ndarray, v: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Cutting-force position error of axis ``a`` at times ``t`` (axis velocity ``v``, path speed ``speed``)."""
        c = self.spec.cutting
        omega_h, amp, phase = self._harmonics(a)
        periodic = np.sin(np.outer(t, omega_h) + phase) @ amp  # sum_k amp_k sin(k W t + phi_k)
        return -c.static_mm_per_30mm_s * v / 30.0 + speed / 30.0 * periodic

    def _harmonics(self, a: str):
        cached = self._lifted.get(("harmonics", a))
        if cached is None:
            c = self.spec.cutting
            cached = (np.asarray(c.harmonics) * c.spindle_omega, np.asarray(c.amplitude_mm_at_30mm_s), np.asarray(c.phase_rad[a]))
            self._lifted[("harmonics", a)] = cached
        return cached

    def _accelerometer(self, k0, n, u, xi, friction, v_mean, speed):
        """Accelerometer samples whose kernel ``[t - h, t + h]`` ends within this batch's periods.

        Sample ``i`` (device time ``i / rate``) is the second difference of the actual position at
        the device's sample instants ``c_j`` (controller time), ``(y(c_{i+1}) - 2 y(c_i) + y(c_{i-1})) / h^2``:
        the acceleration averaged with the triangle kernel of half-width ``h`` (a two-stage
        integrating front end). Positions at the instants ``c_j`` that fall in this batch are evaluated
        exactly; the last two are carried to the next batch.
        """
        clock, ts, es = self.clock, self.ts, self._accel
        k_end = k0 + n
        # device instants j with floor(c_j / Ts) in [k0, k_end)
        j_hi = math.floor((k_end * ts * clock.scale + clock.offset_s) * clock.rate_hz) + 2
        j = np.arange(es.j_next, max(es.j_next, j_hi))
        t_j = clock.instant(j)
        k_j = np.floor(t_j / ts).astype(np.int64)
        keep = k_j < k_end
        j, t_j, k_j = j[keep], t_j[keep], k_j[keep]
        local = k_j - k0
        tau = t_j - k_j * ts

        frac = tau / ts  # linear interpolation between control instants
        pos = {}
        for a in self.axes:
            m = self.models[a]
            # inside period k, with tau = t - k Ts and u_k held:
            #   xi(t) = e^(s tau) xi_k + (e^(s tau) - 1) / s beta u_k
            # so y(t) = Re(sum_i e^(s_i tau) (c_i xi_k,i + g_i u_k)) - Re(sum_i g_i) u_k, g = c beta / s
            g = m.c_y * m.beta / m.s
            w = xi[a][:n] * m.c_y + np.outer(u[a], g)  # per control period, (N, n)
            e = np.exp(np.outer(tau, m.s))  # (J, n)
            pos[a] = np.einsum("ji,ji->j", e, w[local]).real - g.sum().real * u[a][local]
            if self.parts.friction:
                pos[a] += (1.0 - frac) * friction[a][local] + frac * friction[a][local + 1]
        if self._cutting:
            speed_t = (1.0 - frac) * speed[local] + frac * speed[local + 1]
            for a in self.axes:
                v_t = (1.0 - frac) * v_mean[a][local] + frac * v_mean[a][local + 1]
                pos[a] += self._cutting_position(a, t_j, v_t, speed_t)

        # samples: second differences over consecutive instants, the first two possibly carried
        j_all = np.concatenate((np.arange(j[0] - es.carried, j[0]) if j.size else np.arange(es.j_next - es.carried, es.j_next), j))
        p_all = {a: np.concatenate((self._state[a].p_carry[: es.carried], pos[a])) for a in self.axes}
        i = j_all[1:-1]  # sample i uses instants i-1, i, i+1
        h = 1.0 / (clock.rate_hz * clock.scale)  # sample spacing in controller time
        acc_spec = self.spec.accelerometer
        acc = {}
        for a in self.axes:
            p = p_all[a]
            mean_acc_m_s2 = (p[2:] - 2.0 * p[1:-1] + p[:-2]) * (1e-3 / h**2)
            if self.parts.accel_bias:
                mean_acc_m_s2 = mean_acc_m_s2 + acc_spec.bias_m_s2
            if self.parts.accel_noise and acc_spec.noise_rms_m_s2 > 0:
                mean_acc_m_s2 = mean_acc_m_s2 + acc_spec.noise_rms_m_s2 * self._rng[a].standard_normal(i.size)
            acc[a] = mean_acc_m_s2
        if j.size:
            es.j_next = int(j[-1]) + 1
            es.carried = min(2, j_all.size)
            for a in self.axes:
                self._state[a].p_carry = p_all[a][-es.carried :].copy()
        t_dev = i / clock.rate_hz
        return t_dev, clock.instant(i), acc


#: Batches up to this length use cached lifted (Toeplitz) maps for the recursions; longer ones
#: run them through ``scipy.signal.lfilter`` (same result to round-off, ~1e-15 relative).
_LIFTED_MAX = 256


def _friction_lowpass(f_in: np.ndarray, zi: np.ndarray, cache: dict) -> tuple[np.ndarray, np.ndarray]:
    """``d[k] = a d[k-1] + b f_in[k]`` over the instants ``k0 .. k0+N`` (``N + 1`` values of ``f_in``).

    ``zi`` is the filter state ``a d[k0-1]``. Returns ``d`` (N+1,) and the state after the first
    ``N`` samples (the next batch starts at instant ``k0 + N`` again).
    """
    n = f_in.size - 1
    b, a = FRICTION_LOWPASS_B, FRICTION_LOWPASS_A
    if n == 0:
        return np.array([b * f_in[0] + zi[0]]), zi
    if n + 1 <= _LIFTED_MAX:
        key = ("friction", n + 1)
        lifted = cache.get(key)
        if lifted is None:
            k = np.arange(n + 1)
            lag = k[:, None] - k[None, :]
            lifted = (a ** k.astype(float), np.where(lag >= 0, b * a ** np.maximum(lag, 0).astype(float), 0.0))
            cache[key] = lifted
        powers, toeplitz = lifted
        d = powers * zi[0] + toeplitz @ f_in
        return d, np.array([a * d[n - 1]])
    d, zf = lfilter([b], [1.0, -a], f_in[:n], zi=zi)
    return np.append(d, b * f_in[n] + zf[0]), zf


def _modal_states(m: ModalAxis, xi0: np.ndarray, u: np.ndarray, cache: dict | None = None) -> np.ndarray:
    """Modal states at the control instants ``k0 .. k0+N``: ``xi_{k+1} = lam xi_k + beta_d u_k``.

    Returns shape ``(N + 1, n)``; row 0 is ``xi0``. Short batches (closed-loop windows) use the
    lifted form ``xi = lam^k xi0 + T u`` with ``T[k, m] = beta_d lam^(k-1-m)`` (cached per length in
    ``cache``); long ones one first-order ``lfilter`` per mode.
    """
    n = u.size
    if n <= _LIFTED_MAX:
        key = (id(m), n)
        lifted = None if cache is None else cache.get(key)
        if lifted is None:
            k = np.arange(n + 1)
            powers = m.lam[None, :] ** k[:, None]  # (N+1, n)
            lag = k[:, None] - 1 - np.arange(n)[None, :]  # (N+1, N): k - 1 - m
            toeplitz = np.where((lag >= 0)[:, :, None], m.lam[None, None, :] ** np.maximum(lag, 0)[:, :, None], 0.0)
            lifted = (powers, toeplitz * m.beta_d[None, None, :])
            if cache is not None:
                cache[key] = lifted
        powers, toeplitz = lifted
        return powers * xi0[None, :] + np.einsum("kmi,m->ki", toeplitz, u)
    out = np.empty((n + 1, m.order), dtype=complex)
    for i in range(m.order):
        # transposed direct form II with b0 = 0: the filter state *is* xi
        y, zf = lfilter([0.0, m.beta_d[i]], [1.0, -m.lam[i]], u, zi=[xi0[i]])
        out[:-1, i] = y
        out[-1, i] = zf[0]
    return out
