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
  ``encoder.resolution_mm`` (with the grating's offset against the path's origin, ``encoder_offset_mm``
  per axis: where the counts change; the reading is unbiased).
- **Accelerometer**: one acquisition device for all axes with its own clock. Sample ``i`` is
  stamped ``t_dev = i * (1 / sample_rate_hz)`` in device time, the instant ``c_i`` in controller time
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

Run-to-run conditions
---------------------
What the machine file cannot fix and a real shop does not control: the spindle's angle when the
run starts (``spindle_angle_rad``: harmonic ``k``'s phase is ``φ_k + k θ0``) and the encoder
gratings' offsets. Both default to 0 (the file as written); :func:`run_conditions` draws them
from a seed (uniform), which is how the closed loop's runs differ from one seed to the next
(:class:`workbench.feedrate.plant.SimulatedPlant`).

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
class _AccelState:
    j_next: int  # index of the next device sample instant to evaluate
    p_carry: np.ndarray  # positions at the last (up to 2) evaluated instants, (carried, axes), mm


@dataclass
class _Clock:
    rate_hz: float
    offset_s: float
    scale: float  # t_dev = offset_s + scale * t

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def stamp(self, j: np.ndarray) -> np.ndarray:
        """Device time stamp of sample ``j``: ``j * period_s`` (the form a block log stores exactly)."""
        return j * self.period_s

    def instant(self, j: np.ndarray) -> np.ndarray:
        """Controller time of device sample ``j`` (device time ``j * period_s``)."""
        return (self.stamp(j) - self.offset_s) / self.scale

    def first_instant(self) -> int:
        """Smallest device sample index at controller time >= 0."""
        j = math.ceil(self.offset_s * self.rate_hz)
        while self.instant(np.array([j - 1]))[0] >= 0:
            j -= 1
        while self.instant(np.array([j]))[0] < 0:
            j += 1
        return j


def run_conditions(spec, seed: int) -> dict:
    """A run's conditions drawn from ``seed`` (see the module doc, "Run-to-run conditions"): the
    spindle's angle uniform in [0, 2π) and each encoder grating's offset uniform within one
    resolution step; keyword arguments of :class:`SimulatedMachine`. The stream is apart from
    the accelerometer noise's (the same seed gives both)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    angle = float(rng.uniform(0.0, 2 * np.pi))
    res = spec.encoder.resolution_mm
    return {"spindle_angle_rad": angle, "encoder_offset_mm": {a: float(rng.uniform(-0.5, 0.5) * res) for a in spec.axes}}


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
    spindle_angle_rad : the spindle's angle at time 0 (rad; machining): harmonic ``k`` of the
        cutting force is shifted by ``k`` times it.
    encoder_offset_mm : axis -> offset of its encoder's grating (mm, within one resolution step):
        the reading is ``res round((x + o) / res) - o``.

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
    spindle_angle_rad: float = 0.0
    encoder_offset_mm: Mapping[str, float] | None = None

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
        self._stack_models()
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
        u0 = np.zeros(len(self.axes))
        for i, a in enumerate(self.axes):
            u0[i] = float(init.get(a, 0.0))
            if not math.isfinite(u0[i]):
                raise SimulationInputError(f"initial_command_mm.{a}: expected a finite number, found {u0[i]}")
        self._xi = -self._beta * u0[:, None] / self._s  # (axes, modes): rest under the held command
        self._y_prev = np.array([self.models[a].dc_gain for a in self.axes]) * u0  # dynamics-only position
        self._friction_zi = np.zeros(len(self.axes))  # state of the friction low-pass, per axis
        self._accel = _AccelState(j_next=self.clock.first_instant(), p_carry=np.zeros((0, len(self.axes))))
        seeds = np.random.SeedSequence(self.seed).spawn(len(self.axes))
        self._rng = {a: np.random.default_rng(s) for a, s in zip(self.axes, seeds)}

    def _stack_models(self) -> None:
        """All axes in one set of arrays, shape (axes, modes), padded with inert modes."""
        n_axes, n_modes = len(self.axes), max(m.order for m in self.models.values())
        fields_ = {"s": -1.0, "beta": 0.0, "c_y": 0.0, "beta_d": 0.0}
        out = {k: np.full((n_axes, n_modes), fill, dtype=complex) for k, fill in fields_.items()}
        for i, a in enumerate(self.axes):
            m = self.models[a]
            for k in fields_:
                out[k][i, : m.order] = getattr(m, k)
        self._s, self._beta, self._c_y, self._beta_d = out["s"], out["beta"], out["c_y"], out["beta_d"]
        self._lam = np.exp(self._s * self.ts)
        self._g = self._c_y * self._beta / self._s  # y(t) inside a period: see _accelerometer
        self._g_sum = self._g.sum(axis=1).real
        ax = [self.spec.axes[a] for a in self.axes]
        offsets = dict(self.encoder_offset_mm or {})
        unknown = set(offsets) - set(self.axes)
        if unknown:
            raise SimulationInputError(f"encoder_offset_mm: unknown axis {sorted(unknown)[0]!r}; machine axes: {', '.join(self.axes)}")
        self._enc_offset = np.array([float(offsets.get(a, 0.0)) for a in self.axes])[:, None]  # (axes, 1)
        self._coulomb = np.array([x.coulomb_mm for x in ax])
        self._v0 = np.array([x.friction_v0_mm_s for x in ax])
        c = self.spec.cutting
        self._omega_h = np.asarray(c.harmonics) * c.spindle_omega  # (H,)
        self._amp = np.asarray(c.amplitude_mm_at_30mm_s)  # (H,)
        phase = np.array([c.phase_rad[a] for a in self.axes]) + np.asarray(c.harmonics) * self.spindle_angle_rad  # (axes, H)
        self._amp_cos = (self._amp * np.cos(phase)).T  # (H, axes)
        self._amp_sin = (self._amp * np.sin(phase)).T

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
        cmd = np.stack([u[a] for a in self.axes], axis=1)  # (N, axes)
        n = cmd.shape[0]
        k0, ts = self.k, self.ts
        t_ctrl = (k0 + np.arange(n + 1)) * ts  # control instants k0 .. k0+N

        # -- dynamics at the control instants: modal state xi_k and position for k0..k0+N -----
        xi = _modal_states(self._lam, self._beta_d, self._xi, cmd, self._lifted)  # (N+1, axes, modes)
        y_dyn = np.einsum("kai,ai->ka", xi, self._c_y).real  # (N+1, axes)
        # axis velocity over the last control period (what friction and cutting see)
        v_mean = np.diff(y_dyn, axis=0, prepend=self._y_prev[None, :]) / ts

        # -- position disturbances at the control instants -----------------------------------
        if self.parts.friction:
            f_in = -self._coulomb * np.tanh(v_mean / self._v0)
            friction, friction_zf = _friction_lowpass(f_in, self._friction_zi, self._lifted)
        else:
            friction, friction_zf = np.zeros_like(y_dyn), self._friction_zi
        position = y_dyn + friction
        speed = None
        if self._cutting:
            speed = np.sqrt(np.sum(v_mean**2, axis=1))
            position = position + self._cutting_position(t_ctrl, v_mean, speed)
        position = position[:n].T.copy()  # (axes, N)
        res = self.spec.encoder.resolution_mm
        if self.parts.quantization:
            o = self._enc_offset
            encoder = np.round((position + o) / res) * res - o
        else:
            encoder = position.copy()

        # -- accelerometer --------------------------------------------------------------------
        acc_t_dev, acc_t, acc = self._accelerometer(k0, n, cmd, xi, friction, v_mean, speed)

        # -- carry the state ------------------------------------------------------------------
        self._xi = xi[n]
        if n:
            self._y_prev = y_dyn[n - 1].copy()
        self._friction_zi = np.asarray(friction_zf, dtype=float)
        self.k = k0 + n
        return MachineBatch(
            t_s=t_ctrl[:n].copy(),
            encoder_mm=dict(zip(self.axes, encoder)),
            position_mm=dict(zip(self.axes, position)),
            accel_t_dev_s=acc_t_dev,
            accel_t_s=acc_t,
            accel_m_s2=dict(zip(self.axes, acc)),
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

    def _cutting_position(self, t: np.ndarray, v: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Cutting-force position error at times ``t`` (T,), axis velocities ``v`` (T, axes), path speed (T,)."""
        # sum_k amp_k sin(w_k t + phi_ak) = sin(w t) @ (amp cos phi)^T + cos(w t) @ (amp sin phi)^T
        wt = np.outer(t, self._omega_h)  # (T, H)
        periodic = np.sin(wt) @ self._amp_cos + np.cos(wt) @ self._amp_sin  # (T, axes)
        return -self.spec.cutting.static_mm_per_30mm_s * v / 30.0 + speed[:, None] / 30.0 * periodic

    def _accelerometer(self, k0, n, cmd, xi, friction, v_mean, speed):
        """Accelerometer samples whose kernel ``[t - h, t + h]`` ends within this batch's periods.

        Sample ``i`` (device time ``i * (1 / rate)``) is the second difference of the actual position at
        the device's sample instants ``c_j`` (controller time), ``(y(c_{i+1}) - 2 y(c_i) + y(c_{i-1})) / h^2``:
        the acceleration averaged with the triangle kernel of half-width ``h`` (a two-stage
        integrating front end). Positions at the instants ``c_j`` that fall in this batch are evaluated
        exactly; the last two are carried to the next batch. Returns device stamps (I,), controller
        times (I,) and accelerations (axes, I) in m/s².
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
        frac = (tau / ts)[:, None]  # linear interpolation between control instants

        # inside period k, with tau = t - k Ts and u_k held:
        #   xi(t) = e^(s tau) xi_k + (e^(s tau) - 1) / s beta u_k
        # so y(t) = Re(sum_i e^(s_i tau) (c_i xi_k,i + g_i u_k)) - Re(sum_i g_i) u_k, g = c beta / s
        w = xi[:n] * self._c_y + cmd[:, :, None] * self._g  # per control period, (N, axes, modes)
        e = np.exp(tau[:, None, None] * self._s)  # (J, axes, modes)
        pos = np.einsum("jai,jai->ja", e, w[local]).real - self._g_sum * cmd[local]  # (J, axes)
        if self.parts.friction:
            pos += (1.0 - frac) * friction[local] + frac * friction[local + 1]
        if self._cutting:
            speed_t = (1.0 - frac[:, 0]) * speed[local] + frac[:, 0] * speed[local + 1]
            v_t = (1.0 - frac) * v_mean[local] + frac * v_mean[local + 1]
            pos += self._cutting_position(t_j, v_t, speed_t)

        # samples: second differences over consecutive instants, the first two possibly carried
        first = j[0] if j.size else es.j_next
        carried = es.p_carry.shape[0]
        j_all = np.concatenate((np.arange(first - carried, first), j))
        p_all = np.concatenate((es.p_carry, pos))
        i = j_all[1:-1]  # sample i uses instants i-1, i, i+1
        h = 1.0 / (clock.rate_hz * clock.scale)  # sample spacing in controller time
        acc_spec = self.spec.accelerometer
        acc = ((p_all[2:] - 2.0 * p_all[1:-1] + p_all[:-2]) * (1e-3 / h**2)).T.copy()  # (axes, I)
        if self.parts.accel_bias:
            acc += acc_spec.bias_m_s2
        if self.parts.accel_noise and acc_spec.noise_rms_m_s2 > 0:
            for row, a in zip(acc, self.axes):
                row += acc_spec.noise_rms_m_s2 * self._rng[a].standard_normal(i.size)
        if j.size:
            es.j_next = int(j[-1]) + 1
            es.p_carry = p_all[-2:].copy()
        return clock.stamp(i), clock.instant(i), acc


#: Batches up to this length use cached lifted (Toeplitz) maps for the recursions; longer ones
#: run them through ``scipy.signal.lfilter`` (same result to round-off, ~1e-15 relative).
_LIFTED_MAX = 256


def _friction_lowpass(f_in: np.ndarray, zi: np.ndarray, cache: dict) -> tuple[np.ndarray, np.ndarray]:
    """``d[k] = a d[k-1] + b f_in[k]`` over the instants ``k0 .. k0+N`` (``f_in``: (N+1, axes)).

    ``zi`` (axes,) is the filter state ``a d[k0-1]``. Returns ``d`` (N+1, axes) and the state after
    the first ``N`` samples (the next batch starts at instant ``k0 + N`` again).
    """
    n = f_in.shape[0] - 1
    b, a = FRICTION_LOWPASS_B, FRICTION_LOWPASS_A
    if n == 0:
        return b * f_in + zi[None, :], zi
    if n + 1 <= _LIFTED_MAX:
        key = ("friction", n + 1)
        lifted = cache.get(key)
        if lifted is None:
            k = np.arange(n + 1)
            lag = k[:, None] - k[None, :]
            lifted = (a ** k.astype(float), np.where(lag >= 0, b * a ** np.maximum(lag, 0).astype(float), 0.0))
            cache[key] = lifted
        powers, toeplitz = lifted
        d = powers[:, None] * zi[None, :] + toeplitz @ f_in
        return d, a * d[n - 1]
    d, zf = lfilter([b], [1.0, -a], f_in[:n], axis=0, zi=zi[None, :])
    return np.vstack([d, b * f_in[n] + zf[0]]), zf[0]


def _modal_states(lam: np.ndarray, beta_d: np.ndarray, xi0: np.ndarray, u: np.ndarray, cache: dict) -> np.ndarray:
    """Modal states at the control instants ``k0 .. k0+N``: ``xi_{k+1} = lam xi_k + beta_d u_k``.

    ``lam``, ``beta_d``, ``xi0``: (axes, modes); ``u``: (N, axes). Returns (N + 1, axes, modes);
    row 0 is ``xi0``. Short batches (closed-loop windows) use the lifted form
    ``xi = lam^k xi0 + T u`` with ``T[k, m] = beta_d lam^(k-1-m)`` (cached per length); long ones
    one first-order ``lfilter`` per mode.
    """
    n, n_axes = u.shape
    if n <= _LIFTED_MAX:
        key = ("modal", n)
        lifted = cache.get(key)
        if lifted is None:
            k = np.arange(n + 1)
            powers = lam[None] ** k[:, None, None]  # (N+1, axes, modes)
            lag = k[:, None] - 1 - np.arange(n)[None, :]  # (N+1, N): k - 1 - m
            toeplitz = np.where((lag >= 0)[:, :, None, None], lam[None, None] ** np.maximum(lag, 0)[:, :, None, None], 0.0)
            toeplitz = toeplitz * beta_d[None, None]  # (N+1, N, axes, modes)
            # as one batched matrix product per axis: (axes, (N+1) * modes, N)
            per_axis = np.ascontiguousarray(toeplitz.transpose(2, 0, 3, 1).reshape(n_axes, (n + 1) * lam.shape[1], n))
            lifted = (powers, per_axis)
            cache[key] = lifted
        powers, per_axis = lifted
        forced = np.matmul(per_axis, u.T[:, :, None])[..., 0].reshape(n_axes, n + 1, lam.shape[1])
        return powers * xi0[None] + forced.transpose(1, 0, 2)
    out = np.empty((n + 1, *lam.shape), dtype=complex)
    for ia in range(n_axes):
        for i in range(lam.shape[1]):
            # transposed direct form II with b0 = 0: the filter state *is* xi
            y, zf = lfilter([0.0, beta_d[ia, i]], [1.0, -lam[ia, i]], u[:, ia], zi=[xi0[ia, i]])
            out[:-1, ia, i] = y
            out[-1, ia, i] = zf[0]
    return out
