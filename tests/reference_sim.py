"""An independent, slow reference simulation of one axis for the tests.

It shares only the inverse ZOH of the nominal model with the workbench (checked on its own against
``scipy.signal.cont2discrete``). The series connection is assembled by hand from block matrices,
and the state is propagated with ``scipy.linalg.expm`` in real arithmetic (no modal form, no
python-control), so it can evaluate the exact state at any instant.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from workbench.machine.dynamics import inverse_zoh


def series(first, second):
    """State space of ``second(first(u))`` for SISO (A, B, C, D) tuples."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    n1, n2 = a1.shape[0], a2.shape[0]
    a = np.block([[a1, np.zeros((n1, n2))], [b2 @ c1, a2]])
    b = np.vstack([b1, b2 @ d1])
    c = np.hstack([d2 @ c1, c2])
    d = d2 @ d1
    return a, b, c, d


def axis_model(axis, ts, *, mode=True, lag=True):
    """Continuous (A, B, C, D) of the true axis, built without python-control."""
    sys = tuple(np.asarray(m, float) for m in inverse_zoh(axis.nominal_num, axis.nominal_den, ts))
    if mode:
        wp, wz = 2 * math.pi * axis.mode_pole_hz, 2 * math.pi * axis.mode_zero_hz
        zp, zz = axis.mode_pole_damping, axis.mode_zero_damping
        g = (wp / wz) ** 2
        # controllable canonical form of g (s^2 + 2 zz wz s + wz^2) / (s^2 + 2 zp wp s + wp^2)
        a = np.array([[0.0, 1.0], [-(wp**2), -2 * zp * wp]])
        b = np.array([[0.0], [1.0]])
        c = np.array([[g * wz**2 - g * wp**2, g * 2 * zz * wz - g * 2 * zp * wp]])
        d = np.array([[g]])
        sys = series((a, b, c, d), sys)
    if lag and axis.lag_tau_s > 0:
        tau = axis.lag_tau_s
        sys = series((np.array([[-1 / tau]]), np.array([[1 / tau]]), np.array([[1.0]]), np.array([[0.0]])), sys)
    return sys


class ReferenceAxis:
    """Exact ZOH simulation of one axis from rest at the origin; evaluates the state anywhere."""

    def __init__(self, model, ts, u):
        self.a, self.b, self.c, self.d = model
        self.ts = ts
        self.u = np.asarray(u, float)
        n = self.a.shape[0]
        self.n = n
        phi = self._propagator(ts)
        x = np.zeros(n)
        self.x_k = np.empty((self.u.size + 1, n))
        for k, uk in enumerate(self.u):
            self.x_k[k] = x
            x = phi[:n, :n] @ x + phi[:n, n] * uk
        self.x_k[-1] = x

    def _propagator(self, tau):
        n = self.n
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n] = self.a
        aug[:n, n] = self.b[:, 0]
        return scipy.linalg.expm(aug * tau)

    def state(self, t):
        """(state, held command) at controller time ``t`` inside the commanded span."""
        k = int(math.floor(t / self.ts))
        tau = t - k * self.ts
        phi = self._propagator(tau)
        return phi[: self.n, : self.n] @ self.x_k[k] + phi[: self.n, self.n] * self.u[k], self.u[k]

    def position(self, times):
        return np.array([float(self.c[0] @ self.state(t)[0]) for t in times])

    def velocity(self, times):
        out = []
        for t in times:
            x, uk = self.state(t)
            out.append(float(self.c[0] @ (self.a @ x + self.b[:, 0] * uk)))
        return np.array(out)

    def samples(self):
        """Position at the control instants k Ts (k = 0..N-1)."""
        return self.x_k[:-1] @ self.c[0]
