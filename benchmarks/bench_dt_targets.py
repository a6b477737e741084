"""The DT-based method's targets (issue 17) on several seeds and on machines that are not the reference.

For each case (machine file, scenario, seed: the run's spindle angle, encoder gratings and accelerometer noise) the feedrate comparison runs at the seed's
settings with the product's defaults (adaptive margin, the twin's n2 validated on the
pre-training cycle, the conservative profile's path jerk), Eq. 16 as Ĝ: physics-based, DT-based,
oracle, and (``--conservative``) the conservative bisection. Printed per case: cycle time,
samples over the tolerance and max contour error of each method, DT / oracle, the feed's total
variation (DT / physics-based, and each in mm/s: the ratio moves with either), and the targets:

- DT-based: 0 samples over the tolerance, completed, every kinematic limit within 1 %;
- DT-based cycle time <= 1.05 x the oracle's;
- physics-based violates the tolerance (information: the seed's pattern).

Then the DT run's compute per machine and scenario (issue 18): compute / motion, solves per
window, the LP's median, the slowest window against its motion, the windows over it (timed with
``--jobs`` cases at a time, as the main job runs two steps at a time: slower than alone).

With ``--true-c``, as information: the physics-based plan whose C (LPFBS) and prediction both come
from the machine's true linear dynamics (what a perfect identification would buy).

``--contour-price``: the loop's price of a predicted excess over the window's contour limit (inf:
the exact penalty; see ``contour_price`` in ``workbench/feedrate/settings.py``).

Run:  python benchmarks/bench_dt_targets.py [--seeds 0,1,2] [--machines reference,other]
      [--scenarios air,machining] [--conservative] [--true-c] [--contour-price P] [--jobs 2]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MACHINES = {
    "reference": REPO / "datasets" / "machines" / "reference_machine.toml",
    "other": REPO / "tests" / "fixtures" / "machines" / "other_machine.toml",
    "soft": REPO / "tests" / "fixtures" / "machines" / "soft_machine.toml",
    "gantry": REPO / "datasets" / "machines" / "compliant_gantry.toml",
}
#: the seed's settings (DESIGN.md); the internal model at the machine's own cutting harmonics
SETTINGS = {"v_max_mm_s": 30.0, "a_max_m_s2": 1.0, "tolerance_mm": 0.15, "e_max_mm": 0.12, "n_w": 30, "n2": 2, "n3": 30, "ridge_lambda": 0.01, "forgetting": 1.0}


def true_c_run(machine: str, scenario: str, seed: int, lp: str, contour_price: float) -> dict:
    """Information (issue 17, item 3): the physics-based plan whose C and prediction both come from
    the machine's true linear dynamics (what a perfect identification would buy): its metrics."""
    from workbench.feedrate.closed_loop import ClosedLoop, Margin, Servo
    from workbench.path.distance import PathDistance
    from workbench.feedrate.compare import run_metrics, true_linear_models
    from dataclasses import replace

    from workbench.feedrate.lp import Limits
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.feedrate.settings import LOOP
    from workbench.machine import load_machine
    from workbench.path.nurbs import ArcLengthPath, load_nurbs

    spec = load_machine(MACHINES[machine])
    path = ArcLengthPath.from_nurbs(load_nurbs(REPO / "datasets" / "paths" / "butterfly_nurbs.json"))
    lim = Limits(SETTINGS["v_max_mm_s"], SETTINGS["a_max_m_s2"] * 1e3, e_max_mm=SETTINGS["e_max_mm"], path_jerk_mm_s3=SETTINGS["a_max_m_s2"] * 1e3 / 0.02)
    cl = ClosedLoop(path, Servo(true_linear_models(spec)), plant=SimulatedPlant(spec, scenario=scenario, seed=seed), limits=lim, loop=replace(LOOP, lp=lp, contour_price=contour_price), contour=Margin(priced_to_mm=SETTINGS["tolerance_mm"]))  # fmt: skip
    r = cl.run("physics_true_c", audit_every=True)
    r.contour_mm = PathDistance(path)(r.x_enc)
    return run_metrics(r, ts=spec.ts, tolerance_mm=SETTINGS["tolerance_mm"], limits=lim, length_mm=path.length_mm)


def run_case(machine: str, scenario: str, seed: int, conservative: bool, lp: str = "spline", true_c: bool = False, linearization: str = "sequential", contour_price: float | None = None) -> dict:
    """One comparison through the pipeline step (the defaults a user gets); its metrics per method."""
    from workbench.machine import load_machine
    import workbench.driver  # noqa: F401 - the pipeline steps installed
    from workbench.pipeline.registry import call_step

    from workbench.feedrate.settings import LOOP

    contour_price = LOOP.contour_price if contour_price is None else contour_price
    spec = load_machine(MACHINES[machine])
    harmonics = [int(h) for h in spec.cutting.harmonics] if scenario == "machining" else None
    methods = (["conservative"] if conservative else []) + ["physics", "dt", "oracle"]
    t0 = time.perf_counter()
    c = call_step(  # the step's defaults (a user's), at the seed's settings
        "feedrate_comparison", MACHINES[machine], REPO / "datasets" / "paths" / "butterfly_nurbs.json", scenario=scenario,
        spindle_harmonics=harmonics, methods=methods, lp=lp, linearization=linearization, contour_price=contour_price, seed=seed, **SETTINGS,
    )  # fmt: skip
    metrics = dict(c.metrics)
    if true_c:
        metrics["physics_true_c"] = true_c_run(machine, scenario, seed, lp, contour_price)
    out = {"machine": machine, "scenario": scenario, "seed": seed, "wall_s": time.perf_counter() - t0, "metrics": metrics,
           "lags": {m: {a: v["n2"] for a, v in r.extra.get("twin_lags", {}).items()} for m, r in c.runs.items()}}  # fmt: skip
    return out


def verdicts(case: dict) -> dict:
    m = case["metrics"]
    dt, orc, phys = m["dt"], m["oracle"], m["physics"]
    return {
        "dt_holds": dt["tolerance_violation_samples"] == 0 and dt["completed"] and dt["limits_within_1pct"],
        "dt_within_1.05_oracle": dt["cycle_time_s"] <= 1.05 * orc["cycle_time_s"],
        "physics_violates": phys["tolerance_violation_samples"] > 0,
    }


def main() -> None:
    from workbench.feedrate.settings import LOOP
    from workbench.settings import specs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2", help="seeds (comma-separated): each run's conditions and noise")
    ap.add_argument("--machines", default="reference,other", help=f"machine files among {', '.join(MACHINES)}")
    ap.add_argument("--scenarios", default="air,machining")
    ap.add_argument("--conservative", action="store_true", help="also the conservative bisection (its gain over conservative)")
    ap.add_argument("--jobs", type=int, default=2, help="cases run in parallel (processes)")
    ap.add_argument("--lp", default="spline", choices=("spline", "samples"), help="the window LP's formulation")
    ap.add_argument("--linearization", default=LOOP.linearization, choices=specs(LOOP)["linearization"].choices, help="where each window's LP is linearized")
    ap.add_argument("--true-c", action="store_true", help="also, as information, the physics-based plan with C and prediction from the machine's true linear dynamics")
    ap.add_argument("--contour-price", type=float, default=LOOP.contour_price, help="the price of a predicted excess over the window's contour limit, up to the tolerance (inf: the exact penalty)")
    args = ap.parse_args()
    cases = [(mc, sc, int(s)) for mc in args.machines.split(",") for sc in args.scenarios.split(",") for s in args.seeds.split(",")]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(run_case, *zip(*cases), [args.conservative] * len(cases), [args.lp] * len(cases), [args.true_c] * len(cases), [args.linearization] * len(cases), [args.contour_price] * len(cases)))
    print(f"{len(results)} case{'s' if len(results) != 1 else ''} in {time.perf_counter() - t0:.0f} s ({min(args.jobs, len(results))} processes), lp = {args.lp}, linearization = {args.linearization}, contour_price = {args.contour_price:g}")
    head = f"{'machine':10s} {'scenario':10s} {'seed':>4s} | {'physics s / over / µm':>22s} | {'DT s / over / µm':>20s} | {'oracle s / over / µm':>21s} | {'DT/oracle':>9s} | {'n2 DT x,y':>9s} | {'TV DT/phys':>10s} | targets"
    print(head)
    print("-" * len(head))
    fails = 0
    for r in results:
        m = r["metrics"]

        def cell(k):
            d = m[k]
            return f"{d['cycle_time_s']:6.2f} {d['tolerance_violation_samples']:4d} {d['max_contour_error_mm'] * 1e3:5.0f}"

        v = verdicts(r)
        ok = v["dt_holds"] and v["dt_within_1.05_oracle"]
        fails += not ok
        lags = r["lags"].get("dt", {})
        tv = m["dt"]["feed_total_variation_mm_s"] / m["physics"]["feed_total_variation_mm_s"]
        extra = f" | {100 * (1 - m['dt']['cycle_time_s'] / m['conservative']['cycle_time_s']):.1f} % faster than conservative" if "conservative" in m else ""
        if "physics_true_c" in m:
            extra += f" | physics with C from the true dynamics: {cell('physics_true_c')}"
        extra += f" | feed TV DT / physics {m['dt']['feed_total_variation_mm_s']:.0f} / {m['physics']['feed_total_variation_mm_s']:.0f} mm/s"
        print(f"{r['machine']:10s} {r['scenario']:10s} {r['seed']:4d} | {cell('physics'):>22s} | {cell('dt'):>20s} | {cell('oracle'):>21s} | "
              f"{m['dt']['cycle_time_s'] / m['oracle']['cycle_time_s']:9.3f} | {lags.get('x', '-')!s:>4s},{lags.get('y', '-')!s:<4s} | {tv:10.2f} | "
              + ", ".join(f"{k} {'yes' if val else 'NO'}" if k != "physics_violates" else f"{k} (information) {'yes' if val else 'no'}" for k, val in v.items()) + extra)  # fmt: skip
    print(f"DT targets (holds the tolerance, within 1.05 x the oracle) met in {len(results) - fails} of {len(results)} cases")
    for who in ("dt", "oracle"):
        over = [r["metrics"][who]["tolerance_violation_samples"] for r in results]
        peak = max(r["metrics"][who]["max_contour_error_mm"] for r in results)
        print(f"{who}: {sum(over)} samples over the tolerance in {sum(o > 0 for o in over)} of {len(results)} cases (largest contour error {peak * 1e3:.0f} µm)")
    for sc in args.scenarios.split(","):
        rs = [r for r in results if r["scenario"] == sc]
        if rs:
            tv = [r["metrics"]["dt"]["feed_total_variation_mm_s"] / r["metrics"]["physics"]["feed_total_variation_mm_s"] for r in rs]
            cyc = [r["metrics"]["dt"]["cycle_time_s"] for r in rs]
            print(f"{sc}: DT feed TV / physics median {np.median(tv):.2f} (range {min(tv):.2f}-{max(tv):.2f}), DT cycle time median {np.median(cyc):.2f} s")
    print_compute(results, min(args.jobs, len(results)))


def print_compute(results: list, jobs: int) -> None:
    """The DT run's compute per machine and scenario (over the seeds): compute / motion, LP solves
    and their median time, and each window's compute against its motion (a controller that queues
    one window ahead has one window's motion to plan the next): the slowest window, the windows
    that took longer than their motion, the windows that ran the planner's sequence."""
    print(f"DT compute ({f'{jobs} cases at a time: timed while the other processes run' if jobs > 1 else 'one case at a time'}; issue 18's goals: compute / motion <= 0.05, LP median <= 1 ms, no window over its motion)")
    print("  compute / motion: the median over the seeds (their range); slowest window: its compute in ms (its share of the window's motion);"
          " over: windows whose compute took longer than their motion; sequence: windows whose plan ran the planner's sequence (no one-solve start held)")
    head = f"{'machine':10s} {'scenario':10s} | {'compute / motion':>22s} | {'solves / window':>15s} | {'LP median ms':>12s} | {'slowest window ms (share)':>25s} | {'over':>4s} | {'sequence':>8s} | goal 0.05"
    print(head)
    print("-" * len(head))
    groups: dict = {}
    for r in results:
        groups.setdefault((r["machine"], r["scenario"]), []).append(r["metrics"]["dt"])
    for (mc, sc), ms in groups.items():
        cm = [m["compute_over_motion"] for m in ms]
        wc = [m["window_compute_ms"] for m in ms]
        windows = sum(round(m["motion_time_s"] * 1e3 / w["window_ms"]) for m, w in zip(ms, wc))
        solves = sum(m["lp_solve_ms"]["solves"] for m in ms)
        slow = max(wc, key=lambda w: w["max"])
        ratio, window = f"{np.median(cm):.3f} ({min(cm):.3f}-{max(cm):.3f})", f"{slow['max']:.1f} ({slow['max_over_window']:.2f})"
        print(f"{mc:10s} {sc:10s} | {ratio:>22s} | {solves / windows:15.2f} | {np.median([m['lp_solve_ms']['median'] for m in ms]):12.2f} | "
              f"{window:>25s} | {sum(w['over_window'] for w in wc):4d} | {sum(w.get('sequence_windows', 0) for w in wc):8d} | {'met' if max(cm) <= 0.05 else 'not met'}")  # fmt: skip
    wc = [r["metrics"]["dt"]["window_compute_ms"] for r in results]
    cm = [r["metrics"]["dt"]["compute_over_motion"] for r in results]
    slow = max(wc, key=lambda w: w["max"])
    print(f"dt compute: compute / motion median {np.median(cm):.3f} (range {min(cm):.3f}-{max(cm):.3f}) over {len(results)} runs; "
          f"the slowest window {slow['max']:.1f} ms ({slow['max_over_window']:.2f} of its motion); windows longer than their motion: {sum(w['over_window'] for w in wc)}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
