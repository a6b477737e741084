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

- ``square``: the closed-loop comparison on a 10 mm square (tests/test_feedrate_lp.py::
  test_comparison_on_a_square_...): each method's largest RMS prediction error and cycle time;
- ``linearization``: solves per window and cycle samples of each linearization on a line and a
  square (test_one_solve_at_the_free_run_...);
- ``sec31``: the §3.1 scan's reductions (%) over λ and the feature unit, and the study's own
  reduction (tests/test_paper.py::test_the_committed_metrics_match_the_cheap_parts_rerun_now).

    python benchmarks/bench_variation.py            # every variant (about 6 minutes on 2 cores)
    python benchmarks/bench_variation.py --worker   # the figures in this process, as JSON
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

VARIANTS = {
    "default": {},
    "Prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "Sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "no X86_V3 SIMD": {"NPY_DISABLE_CPU_FEATURES": "X86_V3"},
    "1 BLAS thread": {"OPENBLAS_NUM_THREADS": "1"},
}


def figures() -> dict:
    import numpy as np

    from workbench.feedrate.closed_loop import ClosedLoop
    from workbench.feedrate.compare import run_comparison
    from workbench.feedrate.lp import Limits
    from workbench.feedrate.plant import SimulatedPlant
    from workbench.machine import load_machine
    from workbench.path.shapes import line, square

    spec = load_machine()
    models = {a: (np.array(spec.axes[a].nominal_num), np.array(spec.axes[a].nominal_den)) for a in "xy"}
    out: dict = {}
    c = run_comparison(square(10.0), spec, models, scenario="air", limits=Limits(30.0, 1000.0, e_max_mm=0.12), tolerance_mm=0.15, bisection_steps=3)
    out["square"] = {m: {"max_rms_prediction_error_mm": max(v["rms_prediction_error_mm"].values()), "cycle_time_s": v["cycle_time_s"],
                         "max_contour_error_mm": v["max_contour_error_mm"]} for m, v in c.metrics.items() if m != "conservative"}  # fmt: skip
    lim = Limits(30.0, 1000.0, e_max_mm=0.05)
    lin = {}
    for name, path in (("line", line(20.0)), ("square", square(10.0))):
        for how in ("cruise", "warm", "tail", "free", "sequential"):
            r = ClosedLoop(path, models, plant=SimulatedPlant(spec, scenario="air"), limits=lim, linearization=how).run("physics", audit_every=True, max_windows=2000)
            lin[f"{name}.{how}"] = {"solves_per_window": len(r.solve_ms) / (r.p.size // 30), "samples": int(r.p.size)}
    out["linearization"] = lin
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true", help="compute the figures in this process and print them as JSON")
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(figures()))
        return 0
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
