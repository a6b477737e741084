"""Speed of the feedrate optimization (issue 18): the DT closed loop's compute against motion, by
part, in this process for each pair of LP formulation / linearization: the window LP on B-spline
coefficients (``spline``, the default) or on every sample (``samples``, the issue-7 formulation);
linearized first once over the whole horizon where the plan will likely go (the previous plan's
tail without its final braking, slowed for the path's turns: ``warm``, the default, about 1.2
solves per window) or at the previous plan's tail held at its end (``tail``, the default before:
1.7), once more at its plan where that fails on the true path, the same at the entry speed held
(``cruise``) or at the free run (``free``), or by the sequence alone (``sequential``: 4-5.5).

- The comparison's DT-based run (the seed's settings on reference machine v2, the product's
  defaults: adaptive margin, validated lags; Eq. 16 as Ĝ; the twin pre-trained on the physics-based
  cycle) on the butterfly, air and machining, once per pair. Printed per run: compute /
  motion (goal <= 0.10, issue 37's; issue 18 asked 0.05; the seed's whole machining trajectory took 2.04 s, about 0.1 of its motion),
  split into the parts of the loop (medians over --repeat rounds: LP rows and solve, the servo maps, LPFBS commands, the twin's
  prediction and RLS, the true-path checks, the warm guess, the rest), solves per window (goal: about 1), LP
  median / p99 (goal <= 1 ms / 3 ms), cycle time, samples over the tolerance, max contour error; each
  window's compute (median, p99, max) against the window's motion (a controller that queues one
  window ahead has one window's motion for it).
  The machine's own simulation is not compute (it stands for the real machine) and is printed apart.
- Every LP of the spline run's air cycle solved again (a sample of 300): by ``SplineLP`` and by the
  cvxpy model of the same LP (the reference the tests hold it to), and every LP of the samples run
  by ``MatrixLP`` and the per-sample cvxpy model: median / p99 solve time and the largest difference
  of the optima (in samples of travel at the feed limit).

- ``--deadline-ms D``: also each pair with a deadline of D ms for each window's plan (a real
  controller's: past it the planner's sequence stops at the first plan of its own that holds; see
  ``workbench/feedrate/planner.py``); those runs depend on the machine's speed, so the rounds'
  cycle times and samples over are printed as ranges.

Run:  python benchmarks/bench_feedrate.py [--scenarios air,machining] [--forms spline/warm,spline/tail,samples/sequential] [--repeat 3] [--deadline-ms 30]
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from dataclasses import replace

import numpy as np

from workbench.feedrate.settings import LIMITS, LOOP

PARTS = {  # (class path, method) -> part
    ("workbench.feedrate.lp", "SplineLP", "_fill"): "LP rows",
    ("workbench.feedrate.lp", "MatrixLP", "_rows"): "LP rows",
    ("workbench.feedrate.lp", "SplineLP", "solve"): "LP solve",
    ("workbench.feedrate.lp", "MatrixLP", "solve"): "LP solve",
    ("workbench.feedrate.planner", "WindowPlanner", "window_data"): "LP data (linearization, contour rows)",
    ("workbench.feedrate.planner", "WindowPlanner", "true_violations"): "true-path checks",
    ("workbench.feedrate.planner", "WindowPlanner", "ahead"): "the warm guess (WindowPlanner.ahead)",
    ("workbench.feedrate.servo", "ServoPredictor", "maps"): "servo maps",
    ("workbench.feedrate.servo", "ServoPredictor", "commands"): "LPFBS commands",
    ("workbench.feedrate.servo", "ServoPredictor", "learn"): "twin: prediction and RLS",
    ("workbench.path.distance", "PathDistance", "__call__"): "margin: measured contour error",
    ("workbench.feedrate.plant", "SimulatedPlant", "step"): "machine (simulation, not compute)",
}


def instrument(spent: dict, kept: dict, state: dict):
    """Wrap the loop's parts with timers (accumulated per running method in ``spent``)."""
    import importlib

    from workbench.feedrate.closed_loop import ClosedLoop

    for (mod, cls, meth), part in PARTS.items():
        klass = getattr(importlib.import_module(mod), cls)
        orig = getattr(klass, meth)

        def timed(self, *a, _orig=orig, _part=part, _meth=meth, **k):
            if not state["method"]:  # not inside a closed-loop run
                return _orig(self, *a, **k)
            t0 = time.perf_counter()
            out = _orig(self, *a, **k)
            spent[state["method"]][_part] += time.perf_counter() - t0
            if _meth == "solve":
                kept[state["method"]].append(a[0])
            return out

        setattr(klass, meth, timed)
    run = ClosedLoop.run

    def run_timed(self, method, **k):
        state["method"] = f"{state['tag']} {method}"
        try:
            return run(self, method, **k)
        finally:
            state["method"] = ""

    ClosedLoop.run = run_timed


def _deadline(text: str) -> float:
    from workbench.errors import FeedrateError
    from workbench.feedrate.closed_loop import check_deadline

    try:
        return check_deadline(float(text))
    except (ValueError, FeedrateError) as exc:
        raise argparse.ArgumentTypeError(f"expected a positive number of milliseconds, found {text!r}") from exc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="air,machining")
    ap.add_argument("--forms", default="spline/warm,spline/tail,spline/cruise,spline/sequential,samples/sequential", help="LP formulation / linearization pairs (spline or samples / warm, tail, cruise, free or sequential)")
    ap.add_argument("--resolve", type=int, default=300, help="LPs solved again per formulation (0: none)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds over every pair (times: medians over the rounds; this machine's speed drifts between runs)")
    ap.add_argument("--deadline-ms", type=_deadline, default=None, help="also each pair with this deadline for each window's plan (ClosedLoop(loop=replace(LOOP, deadline_ms=...)): a real controller's; its runs depend on the machine's speed)")
    args = ap.parse_args()

    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.feedrate.lp import MatrixLP, SplineLP, WindowLP
    from workbench.machine import load_machine
    from workbench.path.nurbs import butterfly

    spec = load_machine()
    path = butterfly()
    models = {a: spec.nominal(a) for a in "xy"}
    limits = replace(LIMITS, e_max_mm=0.12)  # the seed's, the conservative profile's path jerk
    spent, kept, state = defaultdict(lambda: defaultdict(float)), defaultdict(list), {"method": "", "tag": ""}
    instrument(spent, kept, state)
    results = defaultdict(list)  # (pair, scenario) -> per round: (comparison, wall s, parts)
    for k in range(args.repeat):  # rounds over every pair in turn, so that a drift of the machine's speed meets them all
        for fl in args.forms.split(","):
            form, lin = fl.split("/") if "/" in fl else (fl, "sequential")
            for dl in (None, args.deadline_ms) if args.deadline_ms is not None else (None,):
                name = fl if dl is None else f"{fl} ({dl:g} ms)"
                for sc in args.scenarios.split(","):
                    state["tag"] = f"{name} {sc} #{k}"
                    omegas = [2 * np.pi * k * spec.cutting.spindle_rpm / 60.0 for k in spec.cutting.harmonics] if sc == "machining" else None
                    t0 = time.perf_counter()
                    c = run_comparison(Contest(path, spec, models, scenario=sc, omegas=omegas, methods=("physics", "dt")), limits=limits, loop=replace(LOOP, lp=form, linearization=lin, deadline_ms=dl))  # fmt: skip
                    results[name, sc].append((c, time.perf_counter() - t0, dict(spent[f"{state['tag']} dt"])))
    print("DT-based closed loop, butterfly, reference machine v2, the seed's settings (compute / motion by part;"
          f" times: medians over {args.repeat} rounds, each round every pair in turn)")
    for (form, sc), rounds in results.items():
        c, wall, _ = rounds[0]
        r, m = c.runs["dt"], c.metrics["dt"]
        same = all(np.array_equal(rr[0].runs["dt"].p, r.p) and np.array_equal(rr[0].runs["dt"].x_enc, r.x_enc) for rr in rounds[1:])
        motion = r.p.size * spec.ts
        windows = r.p.size // 30
        lp_med = np.median([rr[0].metrics["dt"]["lp_solve_ms"]["median"] for rr in rounds])
        lp_p99 = np.median([rr[0].metrics["dt"]["lp_solve_ms"]["p99"] for rr in rounds])
        wc = {q: np.median([rr[0].metrics["dt"]["window_compute_ms"][q] for rr in rounds]) for q in ("median", "p99", "max", "first")}
        window_ms = m["window_compute_ms"]["window_ms"]
        deadline = m.get("deadline_ms")
        if deadline is None:
            differ = "" if same else "; THE ROUNDS' RUNS DIFFER"
        else:  # with a deadline the runs depend on the machine's speed: the rounds' own figures
            cyc = [rr[0].metrics["dt"]["cycle_time_s"] for rr in rounds]
            over = [rr[0].metrics["dt"]["tolerance_violation_samples"] for rr in rounds]
            cut = [rr[0].metrics["dt"]["window_compute_ms"]["deadline_windows"] for rr in rounds]
            differ = (f"; the deadline {deadline:g} ms cut {min(cut)}-{max(cut)} windows short; the rounds: cycle {min(cyc):.2f}-{max(cyc):.2f} s, {min(over)}-{max(over)} samples over"
                      f" (the first round's above; with a deadline the runs depend on the machine's speed)")  # fmt: skip
        print(f"\n{form:18s} {sc:10s} {m['cycle_time_s']:.2f} s cycle, {m['tolerance_violation_samples']} samples over, max {m['max_contour_error_mm'] * 1e3:.0f} µm; "
              f"{m['lp_solve_ms']['solves']} solves in {windows} windows ({m['lp_solve_ms']['solves'] / windows:.1f} per window); "
              f"LP median {lp_med:.2f} ms, p99 {lp_p99:.2f} ms; comparison (physics + DT) {np.median([rr[1] for rr in rounds]):.0f} s wall" + differ)  # fmt: skip
        print(f"  per window: compute median {wc['median']:.2f} ms, p99 {wc['p99']:.2f} ms, max {wc['max']:.2f} ms (the first {wc['first']:.2f} ms) of a {window_ms:.1f} ms window "
              f"(max {wc['max'] / window_ms:.3f} of it; windows over it: {max(rr[0].metrics['dt']['window_compute_ms']['over_window'] for rr in rounds)}); "
              f"{m['window_compute_ms']['sequence_windows']} windows ran the planner's sequence (up to {m['window_compute_ms']['max_solves']} solves): "
              f"{np.median([rr[0].metrics['dt']['window_compute_ms']['sequence_share'] for rr in rounds]):.0%} of the compute")  # fmt: skip
        print(f"  {'part':<40s}{'s':>8s}{'/ motion':>10s}")
        shown_rounds = []
        for cc, _, parts in rounds:
            solve, rows = parts.get("LP solve", 0.0), parts.get("LP rows", 0.0)
            shown = {"LP rows (assembly, inside the solve)": rows, "LP solve (HiGHS and its interface)": solve - rows}
            shown.update({k: v for k, v in parts.items() if k not in ("LP solve", "LP rows", "machine (simulation, not compute)")})
            shown["the rest of the loop"] = cc.runs["dt"].compute_s - sum(shown.values())
            shown["total compute"] = cc.runs["dt"].compute_s
            shown["machine simulation (not compute)"] = parts.get("machine (simulation, not compute)", 0.0)
            shown_rounds.append(shown)
        for key in shown_rounds[0]:
            v = float(np.median([sr[key] for sr in shown_rounds]))
            note = ""
            if key == "total compute":
                totals = [sr[key] / motion for sr in shown_rounds]
                note = f"   (goal <= 0.10, issue 37's; rounds {min(totals):.3f}-{max(totals):.3f})"
            print(f"  {key:<40s}{v:8.3f}{v / motion:10.3f}{note}")
    if args.resolve:
        print("\nThe runs' LPs solved again, in this process (air, the DT run)")
        print(f"  {'formulation':<44s}{'median ms':>10s}{'p99 ms':>9s}{'x cvxpy':>9s}   largest difference of the optima")
        for fl in args.forms.split(","):
            datas = kept.get(f"{fl} air #0 dt", [])
            if not datas:
                continue
            form = fl.split("/")[0]
            sample = datas[:: max(1, len(datas) // args.resolve)][: args.resolve]
            c = results[fl, "air"][0][0]
            keep = 1.0 - LOOP.aim_below  # the LP as the planner builds it (the product's defaults)
            kw = {"ts": spec.ts, "length_mm": path.length_mm, "slack": 1.01 / keep - 1.0, "contour_slack": np.inf, "smoothing": LOOP.smoothing, "n_contour": 90, "contour_price": LOOP.contour_price}
            lim = replace(c.limits, a_max_mm_s2=c.limits.a_max_mm_s2 * keep, e_max_mm=c.limits.e_max_mm * keep)  # the comparison's, in mm
            fast = SplineLP(60, limits=lim, knot_spacing=5, **kw) if form == "spline" else MatrixLP(60, limits=lim, **kw)
            ref = WindowLP(60, limits=lim, knot_spacing=5 if form == "spline" else None, **kw)
            t_f, t_r, diff = [], [], 0.0
            v_step = c.limits.v_max_mm_s * spec.ts / path.length_mm
            for d in sample:
                a, b = fast.solve(d), ref.solve(d)
                t_f.append(a.solve_s * 1e3)
                t_r.append(b.solve_s * 1e3)
                if a.p is not None and b.p is not None:
                    diff = max(diff, float(np.max(np.abs(a.p - b.p))) / v_step)
            name = f"{fl}: {type(fast).__name__} ({fast.n_var} columns x {getattr(fast, 'n_rows', getattr(fast, 'n_ub', 0) + 2)} rows)"
            print(f"  {name:<44s}{np.median(t_f):10.2f}{np.percentile(t_f, 99):9.2f}{np.median(t_f) / np.median(t_r):9.3f}   {diff:.1e} samples of travel ({len(sample)} LPs)")
            print(f"  {'  cvxpy, the same LP (reference)':<44s}{np.median(t_r):10.2f}{np.percentile(t_r, 99):9.2f}{1.0:9.3f}")
            del c


if __name__ == "__main__":
    main()
