"""Speed of the twin's on-line parts (issue 6).

- RLS updates per second of ``HybridModel.partial_fit`` (n2 = 2, n3 = 30, with an internal model
  at two frequencies: 65 features), batches of 30, feature construction included (the exact block
  update, and the sample-by-sample recursion it replaced), next to
  padasip's ``FilterRLS`` of the same size (forgetting mu = 1) on the same feature rows and targets
  in the same process (padasip is installed for this benchmark only: ``pip install padasip``);
  both runs' weights are compared at the end.
- The window's affine map: ``HybridModel.affine_map(30)``, ``Lpfbs.window_map()`` (n_w = 30) and
  the twin's ``x̃ = T x_d + T0`` (:func:`workbench.twin.hybrid.window_map`).

BLAS runs on one thread for all of it, as in the closed loop.

Run:  python benchmarks/bench_twin.py [--samples 20000] [--repeat 3]
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_ingest import (
    best_of,  # same directory: run as `python benchmarks/bench_twin.py`
)

from workbench.lti import Discrete


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from workbench.machine import load_machine
    from workbench.twin.hybrid import HybridModel, window_map
    from workbench.twin.lpfbs import Lpfbs

    ts = 0.002
    rng = np.random.default_rng(0)
    n = args.samples
    t = np.arange(n) * ts
    xh = np.cumsum(rng.normal(size=n)) * 0.01
    x = xh + 0.01 * np.sin(733.0 * t) + 0.005 * np.sin(1466.0 * t) + 1e-3 * rng.normal(size=n)
    oms = [733.0, 1466.0]
    n0 = 300

    def ours():
        m = HybridModel(2, 30, internal_model_omegas=oms, ts=ts).fit(xh[:n0], x[:n0])
        for j in range(n0, n, 30):
            m.partial_fit(xh[j: j + 30], x[j: j + 30])
        return m

    t_ours, m = best_of(args.repeat, ours)
    # the same updates sample by sample (Eq. 5 as written: the recursion the block update replaced)
    block = HybridModel._rls
    HybridModel._rls = classmethod(lambda cls, Psi, x, good, W, P, f0, innov: cls._rls_sequential(Psi, x, good, W, P, f0, innov))
    try:
        t_seq, m_seq = best_of(args.repeat, ours)
    finally:
        HybridModel._rls = block
    d = m.n_features
    # the same rows for padasip, built once (not timed)
    m0 = HybridModel(2, 30, internal_model_omegas=oms, ts=ts).fit(xh[:n0], x[:n0])
    e = x - xh
    et = m0.im_.filter(e, np.zeros(m0.im_.order))[0]
    m0.xhat_hist_, m0.e_hist_, m0.et_hist_ = np.full(2, xh[0]), np.zeros(30), np.zeros(30)
    Psi = m0._features(xh, e, et)[n0:]
    lines = [f"RLS, {d} features, {n - n0} updates in batches of 30 (best of {args.repeat}):"]
    lines.append(f"  workbench HybridModel.partial_fit   {t_ours:7.3f} s   {(n - n0) / t_ours:10.0f} updates/s   (exact block update per batch; features built per batch, guard and health included)")
    lines.append(f"  the same, sample by sample          {t_seq:7.3f} s   {(n - n0) / t_seq:10.0f} updates/s   ({t_seq / t_ours:.2f}x the block update's time; weights differ by {np.max(np.abs(m.W_ - m_seq.W_)) / np.max(np.abs(m.W_)):.1e} relative)")
    try:
        from padasip.filters import FilterRLS

        def theirs():
            f = FilterRLS(n=d, mu=1.0, eps=1.0 / 0.01, w=m0.W_.copy())
            f.R = m0.P_.copy()
            f.run(x[n0:], Psi)
            return f

        t_pa, f = best_of(args.repeat, theirs)
        lines.append(f"  padasip FilterRLS.run               {t_pa:7.3f} s   {(n - n0) / t_pa:10.0f} updates/s   (rows given)")
        lines.append(f"  ratio (padasip time / ours)         {t_pa / t_ours:7.2f}x")
        lines.append(f"  same weights at the end: max |W_ours - W_padasip| / max |W| = {np.max(np.abs(m.W_ - f.w)) / np.max(np.abs(m.W_)):.2e}")
    except ImportError:
        lines.append("  padasip not installed (pip install padasip): no comparison")
    # affine maps
    spec = load_machine()
    ax = spec.axes["x"]
    L = Lpfbs(Discrete(ax.nominal_num, ax.nominal_den, ts), window=30).start(0.0)
    t_am, _ = best_of(max(args.repeat, 5), lambda: m.affine_map(30))
    t_lp, wm = best_of(max(args.repeat, 5), L.window_map)
    mp = HybridModel(2, 30, internal_model_omegas=oms, ts=ts).fit(xh[:n0], x[:n0])
    Pi30, b30 = wm.Pi[:30], wm.b[:30]  # the committed rows, over the whole horizon
    t_tw, _ = best_of(max(args.repeat, 5), lambda: window_map(mp, Pi30, b30))
    lines.append("window maps (n_w = 30):")
    lines.append(f"  HybridModel.affine_map(30)          {t_am * 1e3:7.2f} ms")
    lines.append(f"  Lpfbs.window_map (preview {L.preview})      {t_lp * 1e3:7.2f} ms   (Π cached per knot phase; history term per window)")
    lines.append(f"  twin window_map: T, T0               {t_tw * 1e3:7.2f} ms")
    print("\n".join(lines))


if __name__ == "__main__":
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):  # as the closed loop runs (BLAS on one thread: small matrices), both sides alike
        main()
