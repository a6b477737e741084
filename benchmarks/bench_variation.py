"""How much the numerically sensitive test figures move under last-bit perturbations (issue 38, part).

The README's test command failed on a fresh clone on an AMD EPYC (AVX2, no AVX-512; OpenBLAS's
Haswell kernels) in four tests whose figures had been recorded on another CPU. This benchmark runs
the figures those tests hold, each in a fresh process, under the perturbations a machine brings:

- BLAS kernel types (``OPENBLAS_CORETYPE``: the default this CPU picks, ``Prescott``, ``Sandybridge``),
- numpy's SIMD dispatch (``NPY_DISABLE_CPU_FEATURES=X86_V3``: no AVX2/FMA loops),
- BLAS thread counts (``OPENBLAS_NUM_THREADS=1`` against the default),

and prints each figure's values and spread, so that the tests' tolerances come from a measured
spread (their comments name this record). Kernel types are set here and by hand only, never in
the tests or CI. Figures:

- ``square``: the closed-loop comparison on a 10 mm square (tests/test_comparison.py::
  test_comparison_on_a_square_...): each method's largest RMS prediction error and cycle time;
- ``linearization``: solves per window and cycle samples of each linearization on a line and a
  square (tests/test_planner.py::test_one_solve_at_the_free_run_...);
- ``sec31``: the §3.1 scan's reductions (%) over λ and the feature unit, and the study's own
  reduction (tests/test_paper.py::test_the_committed_metrics_match_the_cheap_parts_rerun_now).

    python benchmarks/bench_variation.py            # every variant (about 6 minutes on 2 cores)
    python benchmarks/bench_variation.py --comparisons [--variants default,Prescott] [--machines reference,gantry] [--seeds 0,...,9]
        # the main comparisons (butterfly, seed's settings, physics / DT / oracle) under each variant
    python benchmarks/bench_variation.py --worker   # the figures in this process, as JSON
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import replace

from workbench.feedrate.settings import LIMITS, LOOP

VARIANTS = {
    "default": {},
    "Prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "Sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "no X86_V3 SIMD": {"NPY_DISABLE_CPU_FEATURES": "X86_V3"},
    "1 BLAS thread": {"OPENBLAS_NUM_THREADS": "1"},
}


def figures() -> dict:
    from workbench.feedrate.closed_loop import ClosedLoop, Servo
    from workbench.feedrate.compare import Contest, run_comparison
    from workbench.feedrate.lp import Limits
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.machine import load_machine
    from workbench.path.shapes import line, square

    spec = load_machine()
    models = {a: spec.nominal(a) for a in "xy"}
    out: dict = {}
    c = run_comparison(Contest(square(10.0), spec, models, scenario="air"), limits=replace(LIMITS, e_max_mm=0.12, path_jerk_m_s3=math.inf), loop=replace(LOOP, bisection_steps=3))
    out["square"] = {m: {"max_rms_prediction_error_mm": max(v["rms_prediction_error_mm"].values()), "cycle_time_s": v["cycle_time_s"],
                         "max_contour_error_mm": v["max_contour_error_mm"]} for m, v in c.metrics.items() if m != "conservative"}  # fmt: skip
    lim = Limits.from_settings(e_max_mm=0.05, path_jerk_mm_s3=None)
    lin = {}
    for name, path in (("line", line(20.0)), ("square", square(10.0))):
        for how in ("cruise", "warm", "tail", "free", "sequential"):
            r = ClosedLoop(path, Servo(models), plant=SimulatedPlant(spec, scenario="air"), limits=lim, loop=replace(LOOP, linearization=how)).run("physics", audit_every=True, max_windows=2000)
            lin[f"{name}.{how}"] = {"solves_per_window": len(r.solve_ms) / (r.p.size // 30), "samples": int(r.p.size)}
    out["linearization"] = lin
    import workbench.driver  # noqa: F401 - the pipeline steps installed
    from workbench.pipeline.registry import call_step

    base = call_step("sec31_run")  # the paper's settings (pipelines/paper.toml's sec31_base)
    scan = call_step("sec31_scan", base)
    out["sec31"] = {"reduction_pct": base.reduction_pct if hasattr(base, "reduction_pct") else None,
                    "scan_reduction_pct": {u: [float(v) for v in row] for u, row in zip(scan.feature_units, scan.reduction_pct)}}  # fmt: skip
    return out


def _flat(d, prefix=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _flat(v, f"{prefix}{k}.")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _flat(v, f"{prefix[:-1]}[{i}].")
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        yield prefix[:-1], float(d)


def comparison_figures(cases: list[tuple[str, str, int]], jobs: int) -> list[dict]:
    """The main comparison (bench_dt_targets.run_case: the feedrate_comparison step at the seed's
    settings, physics, DT and oracle) of each (machine, scenario, seed): the figures a verdict rests on."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(jobs) as pool:
        done = list(pool.map(_one_case, cases))
    return done


def _one_case(case):
    from bench_dt_targets import run_case

    machine, scenario, seed = case
    r = run_case(machine, scenario, seed, conservative=False, linearization="warm")
    keep = ("cycle_time_s", "max_contour_error_mm", "tolerance_violation_samples", "fallbacks")
    return {"machine": machine, "scenario": scenario, "seed": seed, **{f"{m}.{k}": float(r["metrics"][m][k]) for m in ("physics", "dt", "oracle") for k in keep}}


def comparisons(variants: list[str], machines: list[str], seeds: list[int], jobs: int) -> int:
    """Every (machine, scenario, seed) under each variant; then each figure's spread over the
    variants (per case) and over the seeds (per machine and scenario), and issue 38's targets."""
    cases = [(m, s, seed) for m in machines for s in ("air", "machining") for seed in seeds]
    rows = []
    for name in variants:
        env = VARIANTS[name]
        t0 = time.perf_counter()
        full = {**{k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "NPY_DISABLE_CPU_FEATURES")}, **env}
        spec = ",".join(f"{m}:{s}:{seed}" for m, s, seed in cases)
        proc = subprocess.run([sys.executable, __file__, "--worker-comparisons", spec, "--jobs", str(jobs)], env=full, capture_output=True, text=True, cwd=os.path.dirname(os.path.abspath(__file__)))
        if proc.returncode != 0:
            print(f"{name}: failed: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode}")
            continue
        for r in json.loads(proc.stdout.strip().splitlines()[-1]):
            rows.append({"variant": name, **r})
        print(f"{name:<16} {' '.join(f'{k}={v}' for k, v in env.items()) or '(as the machine is)':<34} {len(cases)} cases in {time.perf_counter() - t0:.0f} s", flush=True)
    print()
    print(f"{'variant':<16} {'machine':<10} {'scenario':<10} {'seed':>4} | {'physics s / over / µm':>22} | {'DT s / over / µm':>20} | {'oracle s / over / µm':>21} | DT/oracle | DT fallbacks")
    for r in rows:
        cell = lambda m: f"{r[m + '.cycle_time_s']:7.2f} {int(r[m + '.tolerance_violation_samples']):4d} {r[m + '.max_contour_error_mm'] * 1e3:5.0f}"  # noqa: E731
        print(f"{r['variant']:<16} {r['machine']:<10} {r['scenario']:<10} {r['seed']:4d} | {cell('physics'):>22} | {cell('dt'):>20} | {cell('oracle'):>21} | {r['dt.cycle_time_s'] / r['oracle.cycle_time_s']:.3f}     | {int(r.get('dt.fallbacks', 0)):4d}")
    print()
    print("spread over the variants, per case (largest over the cases of each machine and scenario): DT max contour error µm, DT cycle s")
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["machine"], r["scenario"]), {}).setdefault(r["seed"], []).append(r)
    for (m, sc), by_seed in groups.items():
        d_err = max(max(x["dt.max_contour_error_mm"] for x in v) - min(x["dt.max_contour_error_mm"] for x in v) for v in by_seed.values()) * 1e3
        d_t = max(max(x["dt.cycle_time_s"] for x in v) - min(x["dt.cycle_time_s"] for x in v) for v in by_seed.values())
        errs = [x["dt.max_contour_error_mm"] * 1e3 for v in by_seed.values() for x in v]
        print(f"  {m:<10} {sc:<10} over the variants: DT max error spread {d_err:5.1f} µm, cycle spread {d_t:5.2f} s; over seeds and variants: DT max error {min(errs):.0f}-{max(errs):.0f} µm")
    over = [r for r in rows if r["dt.tolerance_violation_samples"] > 0]
    slow = [r for r in rows if r["dt.cycle_time_s"] > 1.05 * r["oracle.cycle_time_s"]]
    names = ", ".join(f"{r['variant']}/{r['machine']}/{r['scenario']}/{r['seed']}" for r in over)
    print(f"target (issue 38): DT 0 samples over in every run: {len(rows) - len(over)} of {len(rows)} runs" + (f" (over: {names})" if over else ""))
    print(f"target (issue 38): DT within 1.05 x the oracle's cycle: {len(rows) - len(slow)} of {len(rows)} runs; largest DT max contour error {max(r['dt.max_contour_error_mm'] for r in rows) * 1e3:.1f} µm")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true", help="compute the figures in this process and print them as JSON")
    ap.add_argument("--comparisons", action="store_true", help="instead of the tests' figures: the main comparisons (physics, DT, oracle) on --machines x both scenarios x --seeds under --variants")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated among: {', '.join(VARIANTS)}")
    ap.add_argument("--machines", default="reference,soft,other,gantry", help="machine files of bench_dt_targets.MACHINES")
    ap.add_argument("--seeds", default="0,1,2,3,4,5,6,7,8,9")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--worker-comparisons", metavar="CASES", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(figures()))
        return 0
    if args.worker_comparisons:
        cases = [(m, s, int(seed)) for m, s, seed in (c.split(":") for c in args.worker_comparisons.split(","))]
        print(json.dumps(comparison_figures(cases, args.jobs)))
        return 0
    if args.comparisons:
        return comparisons(args.variants.split(","), args.machines.split(","), [int(s) for s in args.seeds.split(",")], args.jobs)
    import threadpoolctl  # noqa: F401 - the kernel each variant ran is printed from the worker's environment

    results = {}
    for name, env in VARIANTS.items():
        t0 = time.perf_counter()
        full = {**{k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "NPY_DISABLE_CPU_FEATURES")}, **env}
        kern = subprocess.run([sys.executable, "-c", "import numpy, threadpoolctl; i = threadpoolctl.threadpool_info()[0]; print(i.get('architecture'), i.get('num_threads'))"],
                              env=full, capture_output=True, text=True).stdout.strip()  # fmt: skip
        proc = subprocess.run([sys.executable, __file__, "--worker"], env=full, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{name}: failed: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode}")
            continue
        results[name] = dict(_flat(json.loads(proc.stdout.strip().splitlines()[-1])))
        print(f"{name:<16} {' '.join(f'{k}={v}' for k, v in env.items()) or '(as the machine is)':<34} OpenBLAS kernel {kern}; {time.perf_counter() - t0:.0f} s", flush=True)
    keys = list(next(iter(results.values())))
    names = list(results)
    print()
    print(f"{'figure':<58} " + " ".join(f"{n[:12]:>12}" for n in names) + f" {'spread':>10} {'rel.':>7}")
    for k in keys:
        vals = [results[n].get(k, float("nan")) for n in names]
        lo, hi = min(vals), max(vals)
        mid = max(abs(lo), abs(hi), 1e-300)
        print(f"{k:<58} " + " ".join(f"{v:12.6g}" for v in vals) + f" {hi - lo:10.3g} {(hi - lo) / mid * 100:6.2g}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
