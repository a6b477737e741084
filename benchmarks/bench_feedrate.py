"""Speed of the feedrate optimization (issue 7): LP solve time per window and compute against motion.

- The DT-based closed loop on the butterfly (air, Eq. 16 as Ĝ, the twin pre-trained on a
  physics-based cycle, paper settings), ``--windows`` windows: compute time split by part (LP
  solves, the servo model's affine maps, the rest) against the motion time (goal: compute /
  motion <= 0.05 on this 2-core machine; the seed's whole machining trajectory took 2.04 s).
- Every LP of that run is kept and solved again, in the same process, by :class:`MatrixLP`
  (matrices to HiGHS, warm basis) and by :class:`WindowLP` (the cvxpy DPP model, the baseline):
  median / p99 solve time (goal: median <= 3 ms) and the largest difference of their optima.

Run:  python benchmarks/bench_feedrate.py [--windows 120]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=120, help="closed-loop windows of 60 ms (the butterfly takes about 230)")
    args = ap.parse_args()

    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.lp import Limits, MatrixLP, WindowLP
    from workbench.machine import load_machine
    from workbench.path.nurbs import butterfly
    from workbench.twin.hybrid import HybridModel

    spec = load_machine()
    path = butterfly()
    models = {a: (np.asarray(spec.axes[a].nominal_num), np.asarray(spec.axes[a].nominal_den)) for a in "xy"}
    limits = Limits(30.0, 1000.0, e_max_mm=0.12)
    phys = ClosedLoop(path, spec, models, scenario="air", limits=limits).run("physics", max_windows=args.windows)
    twins = {a: HybridModel(2, 30, ridge_lambda=0.01).fit(phys.x_pred[:, i], phys.x_enc[:, i]) for i, a in enumerate("xy")}
    cl = ClosedLoop(path, spec, models, scenario="air", limits=limits, twins=twins, seed=1)

    kept, spent = [], {"LP solves": 0.0, "servo maps": 0.0}
    solve, maps = cl.lp.solve, cl._servo_maps

    def timed_solve(data):
        s = solve(data)
        kept.append(data)
        spent["LP solves"] += s.solve_s
        return s

    def timed_maps(*args):
        t0 = time.perf_counter()
        out = maps(*args)
        spent["servo maps"] += time.perf_counter() - t0
        return out

    cl.lp.solve, cl._servo_maps = timed_solve, timed_maps
    r = cl.run("dt", max_windows=args.windows)
    motion = r.p.size * spec.ts
    print(f"DT-based closed loop, butterfly air, {r.p.size // cl.n_w} windows ({motion:.2f} s of motion, p = {r.p[-1]:.3f}), {len(kept)} LP solves")
    print(f"  {'part':<28}{'compute (s)':>12}{'/ motion':>10}")
    rest = r.compute_s - sum(spent.values())
    for name, sec in (*spent.items(), ("the rest (LPFBS, twin, checks)", rest), ("total", r.compute_s)):
        print(f"  {name:<28}{sec:>12.3f}{sec / motion:>10.3f}")
    print(f"  goal: total / motion <= 0.05; solves per window {len(kept) / max(1, r.p.size // cl.n_w):.1f}")

    lp_m = MatrixLP(cl.n_h, ts=cl.ts, length_mm=cl.L, limits=cl.lp_limits, slack=cl.lp.slack, contour_slack=cl.lp.contour_slack, smoothing=cl.lp.smoothing)
    lp_c = WindowLP(cl.n_h, ts=cl.ts, length_mm=cl.L, limits=cl.lp_limits, slack=cl.lp.slack, contour_slack=cl.lp.contour_slack, smoothing=cl.lp.smoothing)
    sample = kept[:: max(1, len(kept) // 200)]
    times = {"MatrixLP (HiGHS direct)": [], "WindowLP (cvxpy, baseline)": []}
    diff = 0.0
    v_step = limits.v_max_mm_s * cl.ts / cl.L
    for data in sample:
        a, b = lp_m.solve(data), lp_c.solve(data)
        times["MatrixLP (HiGHS direct)"].append(a.solve_s * 1e3)
        times["WindowLP (cvxpy, baseline)"].append(b.solve_s * 1e3)
        if a.p is not None and b.p is not None:
            diff = max(diff, float(np.max(np.abs(a.p - b.p))) / v_step)
    base = np.median(times["WindowLP (cvxpy, baseline)"])
    print(f"\nThe run's LPs solved again ({len(sample)} of {len(kept)}; {cl.n_h} samples, contour and smoothing rows)")
    print(f"  {'solver':<28}{'median ms':>10}{'p99 ms':>9}{'x baseline':>11}")
    for name, t in times.items():
        print(f"  {name:<28}{np.median(t):>10.2f}{np.percentile(t, 99):>9.2f}{np.median(t) / base:>11.3f}")
    print(f"  largest difference of the optima: {diff:.2e} samples of travel at the feed limit; goal: median <= 3 ms")


if __name__ == "__main__":
    main()
