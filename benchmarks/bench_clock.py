"""Accuracy and time of the accelerometer clock estimate against the simulation's truth (issue 3).

- The example logs of ``datasets/`` (the 60 s FRF tests, the 26 s butterfly runs): offset and drift
  errors against the truth in their metadata, with the estimate's standard errors.
- The butterfly run (the examples' conservative feed) on every machine file of ``--machines``, in
  air and machining, simulated on ``--seeds`` noise seeds (0 to 17): the largest errors, free and
  with the drift fixed at the value the FRF tests measured (a crystal's drift is stable for
  hours); issue 38's target is every seed within 0.1 ms.
- An hour-long run (``bench_ingest.make_run``): errors and the estimate's time.

Run:  python benchmarks/bench_clock.py [--seeds 18] [--machines reference_machine compliant_gantry] [--minutes 60]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_ingest import make_run  # same directory: run as `python benchmarks/bench_clock.py`

REPO = Path(__file__).resolve().parents[1]


def errors(run, clock) -> tuple[float, float]:
    """(offset error µs, drift error ppm) against the truth in the run's metadata."""
    m = run.meta.extra
    return (clock.offset_s - float(m["truth_clock_offset_s"])) * 1e6, clock.drift_ppm - float(m["truth_clock_drift_ppm"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=18)
    ap.add_argument("--machines", nargs="+", default=["reference_machine", "compliant_gantry"], help="machine files of datasets/machines/")
    ap.add_argument("--minutes", type=float, default=60.0)
    args = ap.parse_args()

    from workbench.feedrate import curvature_limited
    from workbench.feedrate.settings import BUTTERFLY_EXAMPLE_FEED
    from workbench.ingest import read_run
    from workbench.ingest.clock import estimate_clock
    from workbench.ingest.io import from_simulated
    from workbench.machine import load_machine, simulate_run
    from workbench.path.nurbs import butterfly

    print("example logs (datasets/): error against the simulation's truth (standard error)")
    drift_frf = []
    for name in ("frf_x", "frf_y", "butterfly_air", "butterfly_machining"):
        run = read_run(REPO / "datasets" / f"{name}.mcap")
        t0 = time.perf_counter()
        c = estimate_clock(run)
        e_o, e_d = errors(run, c)
        if name.startswith("frf"):
            drift_frf.append(c.drift_ppm)
        print(f"  {name:<22} offset {e_o:+8.2f} µs (±{c.offset_std_s * 1e6:.2f})  drift {e_d:+8.4f} ppm (±{c.drift_std_ppm:.4f})  {time.perf_counter() - t0:5.2f} s")

    fixed = float(np.mean(drift_frf))
    path = butterfly()
    worst = []
    for machine in args.machines:
        spec = load_machine(REPO / "datasets" / "machines" / f"{machine}.toml")
        prof = curvature_limited(path, ts=spec.ts, **BUTTERFLY_EXAMPLE_FEED)
        for scenario in ("air", "machining"):
            free, held, se = [], [], []
            t0 = time.perf_counter()
            for seed in range(args.seeds):
                run = from_simulated(simulate_run(spec, prof.x_d, scenario=scenario, seed=seed), desired_mm=prof.x_d, test="butterfly")
                c = estimate_clock(run)
                free.append(errors(run, c))
                se.append((c.offset_std_s * 1e6, c.drift_std_ppm))
                if machine == "reference_machine":  # the FRF tests are this machine's (its accelerometer's crystal)
                    held.append(errors(run, estimate_clock(run, drift_ppm=fixed))[0])
            free, se = np.abs(np.array(free)), np.array(se)
            worst.append(free[:, 0].max())
            print(f"butterfly on {machine}, {scenario} ({BUTTERFLY_EXAMPLE_FEED['v_max_mm_s']:g} mm/s), seeds 0-{args.seeds - 1}: largest error offset {free[:, 0].max():.1f} µs "
                  f"(seed {int(np.argmax(free[:, 0]))}), drift {free[:, 1].max():.2f} ppm (median standard errors ±{np.median(se[:, 0]):.2g} µs, ±{np.median(se[:, 1]):.2g} ppm); "
                  + (f"drift fixed at the FRF tests' {fixed:.3f} ppm: offset {np.abs(held).min():.1f} to {np.abs(held).max():.1f} µs; " if held else "")
                  + f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    print(f"target (issue 38): every butterfly seed within 100 µs of the truth: largest {max(worst):.1f} µs, {'met' if max(worst) < 100.0 else 'NOT met'}")

    run = make_run(args.minutes)
    t0 = time.perf_counter()
    c = estimate_clock(run)
    wall = time.perf_counter() - t0
    e_o, e_d = errors(run, c)
    print(f"hour-long run ({args.minutes:g} min): offset {abs(e_o):.2f} µs, drift {abs(e_d):.2g} ppm, in {wall:.1f} s")


if __name__ == "__main__":
    main()
