"""Continuous-time dynamics of one simulated axis, in modal form.

The true axis (commanded position ``u`` in mm, held per control period, to actual position ``y``
in mm) is::

    G_true(s) = G_c(s) * M(s) * 1 / (tau s + 1)

- ``G_c``: the continuous-time equivalent of the nominal discrete model (seed Eq. 16), obtained by
  inverting the zero-order-hold sampling: ``[[A_c, B_c], [0, 0]] = logm([[A_d, B_d], [0, I]]) / Ts``
  (the matrix logarithm of the augmented state matrix). ZOH-sampling ``G_c`` gives back the
  nominal model exactly, so with the mode and the lag switched off the encoders reproduce Eq. 16.
- ``M(s) = (wp/wz)^2 (s^2 + 2 zz wz s + wz^2) / (s^2 + 2 zp wp s + wp^2)``: the structural mode
  (unit DC gain).
- ``1 / (tau s + 1)``: the load-angle lag.

The series connection is built with python-control and then diagonalized, ``A = V diag(s) V^-1``:
in modal coordinates ``xi = V^-1 x`` each mode is a first-order system, so the state at the
control instants is ``n`` first-order recursions (``scipy.signal.lfilter``, carried state) and the
state at any instant inside a hold period is exact (``exp(s tau)``, elementwise) — which is what the
accelerometer, sampled on its own clock, needs.

Velocity and acceleration inside a hold period (input ``u`` constant)::

    v = C A x + C B u = Re(c_v . xi) + cb u
    a = C A^2 x + C A B u = Re(c_a . xi) + cab u

When ``C B != 0`` (relative degree 1, as for the nominal models of Eq. 16 alone) the velocity jumps
by ``C B * (u_k - u_{k-1})`` at each command step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from workbench.errors import MachineFileError
from workbench.lti import Discrete
from workbench.machine.spec import AxisSpec

#: A modal basis worse conditioned than this cannot be used to working accuracy.
_MAX_MODAL_CONDITION = 1e8


def inverse_zoh(num, den, ts: float):
    """Continuous-time state space whose ZOH sampling at ``ts`` is ``num/den`` (descending z powers).

    Returns ``(A, B, C, D)`` as numpy arrays (``D`` is zero for a strictly proper model).
    Raises ``ValueError`` if no real continuous equivalent exists (a discrete pole on the negative
    real axis or at the origin).
    """
    import control

    sys_d = control.ss(control.tf(list(num), list(den), ts))
    a_d, b_d, c_d, d_d = (np.asarray(m, dtype=float) for m in (sys_d.A, sys_d.B, sys_d.C, sys_d.D))
    n, m = b_d.shape
    aug = np.block([[a_d, b_d], [np.zeros((m, n)), np.eye(m)]])
    log_aug = scipy.linalg.logm(aug) / ts
    if np.iscomplexobj(log_aug):
        if np.max(np.abs(log_aug.imag)) > 1e-9 * max(1.0, np.max(np.abs(log_aug.real))):
            raise ValueError("the discrete model has no real continuous-time ZOH equivalent")
        log_aug = log_aug.real
    a_c, b_c = log_aug[:n, :n], log_aug[:n, n:]
    # Check the round trip: ZOH sampling must give back (A_d, B_d).
    back = scipy.linalg.expm(np.block([[a_c, b_c], [np.zeros((m, n + m))]]) * ts)
    err = max(np.max(np.abs(back[:n, :n] - a_d)), np.max(np.abs(back[:n, n:] - b_d)))
    if not err < 1e-9:
        raise ValueError(f"inverse ZOH is inaccurate (round-trip error {err:.2e})")
    return a_c, b_c, c_d, d_d


def structural_mode_tf(pole_hz: float, pole_damping: float, zero_hz: float, zero_damping: float):
    """``M(s)`` as a continuous ``control.TransferFunction`` with unit DC gain."""
    import control

    wp, wz = 2 * math.pi * pole_hz, 2 * math.pi * zero_hz
    gain = (wp / wz) ** 2
    return control.tf([gain, gain * 2 * zero_damping * wz, gain * wz**2], [1.0, 2 * pole_damping * wp, wp**2])


@dataclass(frozen=True)
class ModalAxis:
    """An axis model in modal coordinates (all arrays complex, shape ``(n,)``; ``n`` modes).

    Of each complex-conjugate pair of modes only the one with ``Im(s) > 0`` is kept (the input and
    the initial state are real, so the other carries the conjugate state); its output rows are
    doubled, so every output is ``Re(row . xi)``.

    Attributes
    ----------
    s : continuous-time eigenvalues (rad/s), one per real mode or conjugate pair.
    beta : modal input vector ``V^-1 B``.
    c_y, c_v, c_a : output rows for position ``C V``, velocity ``C V S`` and acceleration ``C V S^2``.
    cb, cab : real feedthrough of the held command into velocity (``C B``) and acceleration (``C A B``).
    lam, beta_d : ZOH discretization at ``ts``: ``xi_{k+1} = lam * xi_k + beta_d * u_k``.
    ts : control period (s).
    dc_gain : steady-state position per unit held command.
    paired : bool mask, True where the mode stands for a conjugate pair.
    """

    s: np.ndarray
    beta: np.ndarray
    c_y: np.ndarray
    c_v: np.ndarray
    c_a: np.ndarray
    cb: float
    cab: float
    lam: np.ndarray
    beta_d: np.ndarray
    ts: float
    dc_gain: float
    paired: np.ndarray


    @property
    def order(self) -> int:
        """Number of modes kept (a conjugate pair counts once)."""
        return int(self.s.size)

    def discrete_tf(self):
        """The ZOH-sampled model at ``ts`` as a ``control.TransferFunction`` (for checks and plots)."""
        import control

        # sum_i r_i / (z - lam_i) over all modes (pairs unfolded), assembled as one rational function
        w = np.where(self.paired, 0.5, 1.0)
        lam = np.concatenate([self.lam, np.conj(self.lam[self.paired])])
        res = np.concatenate([(w * self.c_y * self.beta_d), np.conj((w * self.c_y * self.beta_d)[self.paired])])
        num = np.zeros(lam.size, dtype=complex)
        for i in range(lam.size):
            num += res[i] * np.poly(np.delete(lam, i))
        return control.TransferFunction(np.real(num), np.real(np.poly(lam)), self.ts)


def build_axis(axis: AxisSpec, ts: float, *, mode: bool = True, lag: bool = True) -> ModalAxis:
    """Continuous model of ``axis`` (nominal, optionally with the structural mode and the lag), modal form.

    Raises :class:`MachineFileError` naming the axis if the model cannot be built to working accuracy.
    """
    import control

    where = f"axis.{axis.name}"
    try:
        a, b, c, d = inverse_zoh(axis.nominal_num, axis.nominal_den, ts)
    except ValueError as exc:
        raise MachineFileError(f"{where}.nominal_den: {exc}") from None
    if np.any(d != 0):
        raise MachineFileError(f"{where}.nominal_num: the nominal model must be strictly proper")
    sys = control.ss(a, b, c, d)
    if mode:
        sys = control.series(
            control.ss(structural_mode_tf(axis.mode_pole_hz, axis.mode_pole_damping, axis.mode_zero_hz, axis.mode_zero_damping)),
            sys,
        )
    if lag and axis.lag_tau_s > 0:
        sys = control.series(control.ss(control.tf([1.0], [axis.lag_tau_s, 1.0])), sys)
    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    if np.any(d != 0):
        raise MachineFileError(f"{where}: the axis model has a direct feedthrough; a position cannot jump")
    s, v = np.linalg.eig(a)
    cond = np.linalg.cond(v)
    if not cond < _MAX_MODAL_CONDITION:
        raise MachineFileError(
            f"{where}: the axis dynamics have (nearly) repeated poles; modal basis condition number {cond:.1e}"
        )
    if np.any(s.real >= 0):
        raise MachineFileError(f"{where}: the axis dynamics are not stable (pole at s = {s[np.argmax(s.real)]:.4g} rad/s)")
    beta = np.linalg.solve(v, b[:, 0].astype(complex))
    c_y = (c[0] @ v).astype(complex)
    dc_gain = float(np.real(np.sum(-c_y * beta / s)))
    # Real input, real initial state: the two modes of a complex pair carry conjugate states, so keep
    # the one with Im(s) > 0 and count it twice in the outputs.
    is_real = np.abs(s.imag) <= 1e-12 * np.abs(s)
    keep = is_real | (s.imag > 0)
    s, beta, c_y = np.where(is_real, s.real, s)[keep], beta[keep], c_y[keep] * np.where(is_real[keep], 1.0, 2.0)
    lam = np.exp(s * ts)
    return ModalAxis(
        s=s,
        beta=beta,
        c_y=c_y,
        c_v=c_y * s,
        c_a=c_y * s**2,
        cb=float((c @ b)[0, 0]),
        cab=float((c @ a @ b)[0, 0]),
        lam=lam,
        beta_d=(lam - 1.0) / s * beta,
        ts=ts,
        dc_gain=dc_gain,
        paired=~is_real[keep],
    )


def true_linear_model(axis: AxisSpec, ts: float, *, mode: bool = True, lag: bool = True) -> Discrete:
    """The axis's true linear dynamics (nominal × structural mode × lag, ZOH-sampled at ``ts``) as
    a :class:`~workbench.lti.Discrete` (``den[0] = 1``): what the simulator's encoders follow with friction,
    cutting and quantization off, and the oracle's physics model (order 7 on the reference machine).
    ``mode``/``lag`` False: without that part (as the simulator with the part switched off)."""
    tf = build_axis(axis, ts, mode=mode, lag=lag).discrete_tf()
    num = np.trim_zeros(np.asarray(tf.num[0][0], dtype=float), "f")
    den = np.asarray(tf.den[0][0], dtype=float)
    return Discrete(num / den[0], den / den[0], ts)
