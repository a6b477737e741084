"""The closed loop's servo model: the pre-compensation C and the prediction the LP plans with.

:class:`ServoPredictor` holds, per axis, the LPFBS pre-compensation (Ĥ = Ĝ·C, seed Eqs. 7-8;
:class:`~workbench.twin.lpfbs.Lpfbs`) and optionally the twin (the hybrid model, seed Eqs. 1-6):

- :meth:`maps`: the prediction over the horizon as an affine map of the desired positions
  (``T x_d + T0``; physics: LPFBS's, DT: the twin's on top of it, seed Eq. 9) and, where the twin
  has feed harmonics, of the path positions too (``+ Tp p``: the path speed is a difference of p);
- :meth:`commands`: one window's commands ``x_c`` and physics prediction ``x̂``;
- :meth:`learn`: the twin's prediction ``x̃`` of the window just run, then its RLS update from
  the encoders.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AXES = ("x", "y")


@dataclass(frozen=True, eq=False)
class Servo:
    """What a closed loop predicts its servo with: ``models``, axis -> Ĝ
    (:class:`~workbench.lti.Discrete`: LPFBS's C, and the prediction); ``twins``, axis -> a fitted
    :class:`~workbench.twin.hybrid.HybridModel` (the DT; None: physics only); ``plant_models``, axis
    -> the machine's true linear dynamics that the prediction goes through instead of Ĝ (the
    oracle; None: Ĝ)."""

    models: dict
    twins: dict | None = None
    plant_models: dict | None = None


def _extend(x: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([x, np.full(n - x.size, x[-1])]) if n > x.size else x[:n]


class ServoPredictor:
    """Pre-compensation and prediction of both axes (see the module doc).

    ``models``: axis -> Ĝ (:class:`~workbench.lti.Discrete`, sampled at ``ts``); ``plant_models`` (the oracle): the prediction goes through
    these instead (the machine's true linear dynamics) while C stays LPFBS from ``models``;
    ``twins``: axis -> fitted :class:`~workbench.twin.hybrid.HybridModel` (None: physics only).
    ``n_ahead``: samples queued before the horizon (the look-ahead); the maps have
    ``n_ahead + n_h + n_rest`` rows (the rest samples hold the horizon's last position).
    ``length_mm``: the path's length (the path speed of a twin with feed harmonics, from p).
    """

    def __init__(self, models: dict, *, ts: float, x0_mm, n_w: int, n_h: int, n_rest: int, n_ahead: int, twins: dict | None = None, plant_models: dict | None = None, length_mm: float = 1.0):
        from workbench.errors import FeedrateError
        from workbench.twin.lpfbs import Lpfbs

        self.n_w, self.n_h, self.n_rest, self.n_ahead = n_w, n_h, n_rest, n_ahead
        n_pred = n_ahead + n_h + n_rest  # the servo maps' rows
        self.pre = {}
        for i, a in enumerate(AXES):
            plant = None if plant_models is None else plant_models[a].require_rate(ts, f"the {a} axis model", "the loop", FeedrateError)
            models[a].require_rate(ts, f"the {a} axis model", "the loop", FeedrateError)
            pre = Lpfbs(models[a], window=n_w, plant=plant)
            if pre.preview < n_pred:
                pre = Lpfbs(models[a], window=n_w, preview=n_pred, plant=plant)
            self.pre[a] = pre.start(x0_mm[i])
        self.twins = twins
        self.feed_per_p = length_mm / ts  # path speed (mm/s) per unit of p per sample
        self._M = {}  # (axis, id(Π)) -> (Π, Π E): see _extended
        self._next = {}  # axis -> the twin's affine map of the next window to run (set by maps)

    @property
    def rest_commands(self) -> dict:
        """axis -> the command that holds the prediction at the path's start (the plant's reset)."""
        return {a: self.pre[a].u0 for a in AXES}

    def maps(self, x_known=None, p_known=None, x_ref=None) -> dict:
        """Per axis ``(T, T0, Tp)``: the model's prediction over the horizon ``T x_d + T0 + Tp p``
        (``Tp`` None but for a twin with feed harmonics); with the look-ahead, the horizon starts
        after the queued window whose positions ``x_known`` ((n_ahead, 2) mm) are known.
        ``p_known``: (n_ahead + 1,) p of the sample before the queued window (before the horizon
        without the look-ahead) and of the queued window (needed with feed harmonics only).
        ``x_ref``: (n_h, 2) mm, the desired positions of the plan the loop expects over the horizon,
        where a twin's friction feature is taken (needed with it only: it is not linear in x̂).
        ``T``, ``Tp``: (n_h + n_rest, n_h)."""
        out = {}
        k, n = self.n_ahead, self.n_ahead + self.n_h + self.n_rest
        for i, a in enumerate(AXES):
            wm = self.pre[a].window_map(n)
            M = self._extended(a, wm.Pi)
            m0 = wm.b + (M[:, :k] @ x_known[:, i] if k else 0.0)  # the queued window's part is known
            T = M[k:, k: k + self.n_h]  # the rest samples hold the horizon's last position (E)
            Tp = None
            if self.twins is not None:  # the twin on top: only the rows and columns the LP needs
                ref = None
                if self.twins[a].friction_feature:  # the physics prediction of the expected plan
                    if x_ref is None:
                        raise ValueError("maps: a twin with a friction feature needs x_ref (the expected plan's desired positions)")
                    ref = m0 + M[:, k: k + self.n_h] @ x_ref[:, i]
                A, c = self.twins[a].affine_map(n, ref)
                T, m0 = A[k:] @ M[:, k: k + self.n_h], A @ m0 + c
                B = self.twins[a].feed_map(n)
                if B is not None:
                    m0, Tp = self._feed_part(B, m0, p_known)
                # the twin's map of the window run next (its first n_w samples: A is causal), which
                # learn() applies to that window's x̂ (and path speed) instead of predicting it again
                self._next[a] = (A[: self.n_w, : self.n_w], c[: self.n_w], None if B is None else B[: self.n_w, : self.n_w])
            out[a] = (T, m0[k:], Tp)
        return out

    def _feed_part(self, B: np.ndarray, m0: np.ndarray, p_known) -> tuple[np.ndarray, np.ndarray]:
        """The feed harmonics' part of the prediction ``B F`` (``B``: :meth:`~workbench.twin.hybrid.HybridModel.feed_map`
        over the maps' rows) in the horizon's p: the path speed ``F = (L / Ts) Δp`` from ``p_known``
        on (the queued window's known, the horizon's a difference of the plan's p, 0 at rest after
        it). Returns ``(m0 + the known part, Tp)`` (Tp: (n_h + n_rest, n_h), the horizon's rows)."""
        if p_known is None:
            raise ValueError("maps: a twin with feed harmonics needs p_known (the path positions before the horizon)")
        k, n_h, g = self.n_ahead, self.n_h, self.feed_per_p
        p_known = np.asarray(p_known, dtype=float)
        f_known = g * np.diff(p_known)  # the queued window's path speed (n_ahead,)
        Bh = B[:, k: k + n_h]  # the horizon's columns; the rest samples' speed is 0
        # F_h = g (p_h - [p_known[-1], p_h[:-1]]): Bh D p_h - g Bh[:, 0] p_known[-1]
        BD = g * (Bh - np.concatenate([Bh[:, 1:], np.zeros((Bh.shape[0], 1))], axis=1))
        m0 = m0 + (B[:, :k] @ f_known if k else 0.0) - g * Bh[:, 0] * p_known[-1]
        return m0, BD[k:]

    def _extended(self, a: str, Pi: np.ndarray) -> np.ndarray:
        """``Π E``: Π's columns of the known window and the horizon, the rest of its preview summed
        into the horizon's last (E holds the horizon's last value there). Π is LPFBS's, one per knot
        phase (the same array each time the phase comes round), so the product is kept per phase."""
        key = id(Pi)
        hit = self._M.get((a, key))
        if hit is not None and hit[0] is Pi:
            return hit[1]
        n_k = self.n_ahead + self.n_h
        M = np.concatenate([Pi[:, : n_k - 1], Pi[:, n_k - 1:].sum(axis=1, keepdims=True)], axis=1)
        M.flags.writeable = False  # shared by every window of this phase (the physics maps are views of it)
        self._M[(a, key)] = (Pi, M)
        return M

    def commands(self, xd_pre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The window's commands and physics prediction ((n_w, 2) each, mm) from the desired
        positions of the queued window and the plan (``xd_pre``, (n, 2) mm; LPFBS sees them, and
        their last value held over the rest of its preview)."""
        xc_w, xp_w = np.empty((self.n_w, 2)), np.empty((self.n_w, 2))
        for i, a in enumerate(AXES):
            xc_w[:, i], xp_w[:, i] = self.pre[a].step(_extend(xd_pre[:, i], self.pre[a].preview))
        return xc_w, xp_w

    def learn(self, xp_w: np.ndarray, xe_w: np.ndarray, p_w=None) -> np.ndarray:
        """The prediction of the window just run ((n_w, 2) mm): the twin's ``x̃`` (before it learns
        from the encoders ``xe_w``, then RLS), or the physics prediction ``xp_w`` without a twin.
        ``p_w``: (n_w + 1,) p of the sample before the window and of the window (the path speed of
        a twin with feed harmonics)."""
        if self.twins is None:
            return xp_w
        feed = None if p_w is None else self.feed_per_p * np.diff(np.asarray(p_w, dtype=float))
        pred = np.empty_like(xp_w)
        for i, a in enumerate(AXES):
            twin = self.twins[a]
            f = feed if twin.feed_harmonics else None
            nxt = self._next.pop(a, None)  # from maps() of this window, with the weights as they are now
            if nxt is not None and not twin.friction_feature:  # (the friction feature's map was taken at a reference)
                pred[:, i] = nxt[0] @ xp_w[:, i] + nxt[1] + (nxt[2] @ f if nxt[2] is not None else 0.0)
            else:
                pred[:, i] = twin.predict(xp_w[:, i], f)
            twin.partial_fit(xp_w[:, i], xe_w[:, i], f)
        return pred
