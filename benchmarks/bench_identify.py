"""Identification time for a 60 s swept-sine test at 2 kHz (issue 4: goal, FRF + fit under 1 s).

For each axis of the reference machine, two logs: nominal dynamics with the sensors as specified
(where the sampled-data refinement is needed and used) and the full machine (where the FRF fit is
kept). Steps timed (best of ``--repeat``):

- baseline: ``scipy.signal.welch`` of the commanded acceleration alone (one PSD of 30 000 samples),
  in the same process;
- clock: the coarse accelerometer clock estimate and the resampling to the controller grid;
- FRF + fit: Welch H1/H2/coherence and the Sanathanan-Koerner + Levenberg-Marquardt fit;
- refinement: the sampled-data output-error refinement (clock scans, descents);
- total: ``identify_axis`` end to end.

Also printed: the identified model's largest relative error against Eq. 16 over 2-200 Hz (nominal
logs). With ``--seeds N`` it then identifies the nominal logs of N noise seeds per axis and prints
the accuracy per seed (error against Eq. 16, x's resonant pair, the clock against the truth).
Run:  python benchmarks/bench_identify.py [--repeat 3] [--axis x --axis y] [--seeds 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from bench_ingest import best_of  # same directory: run as `python benchmarks/bench_identify.py`


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--axis", action="append", choices=("x", "y"))
    ap.add_argument("--seeds", type=int, default=0, help="also the accuracy over this many noise seeds (nominal dynamics)")
    args = ap.parse_args()

    from scipy.signal import welch

    from workbench.identify.axis import identify_axis, frf_signals
    from workbench.identify.frf import estimate_frf
    from workbench.identify.tffit import fit_tf
    from workbench.ingest import from_simulated
    from workbench.machine import load_machine
    from workbench.machine.signals import frf_test_run
    from workbench.machine.simulator import Parts

    spec = load_machine()
    cases = [("nominal dynamics, sensors on", Parts(mode=False, lag=False, friction=False, cutting=False)), ("full machine", Parts())]
    print(f"identification of a {spec.frf_test.duration_s:g} s swept-sine test, accelerometer {spec.accelerometer.sample_rate_hz:g} Hz, best of {args.repeat}")
    print(f"{'axis':4s} {'log':30s} {'welch (base)':>12s} {'clock':>8s} {'FRF+fit':>8s} {'x base':>7s} {'refine':>8s} {'total':>8s}  {'method':8s} {'max err vs Eq.16':>16s}")
    for axis in args.axis or ["x", "y"]:
        for label, parts in cases:
            _, sim = frf_test_run(spec, axis, parts=parts, seed=0)
            run = from_simulated(sim)
            u_all = np.diff(run.command_mm[axis], 2) / run.ts**2 * 1e-3
            t_base, _ = best_of(args.repeat, lambda: welch(u_all, fs=1 / run.ts, nperseg=2000))
            t_clock, (u, y, clock) = best_of(args.repeat, lambda: frf_signals(run, axis))
            t_fit, _ = best_of(args.repeat, lambda: fit_tf(estimate_frf(u, y, run.ts), 3, 4))
            t_total, model = best_of(args.repeat, lambda: identify_axis(run, axis))
            t_ref = model.timings_s.get("sampled_s", 0.0)
            f = np.linspace(2, 200, 2000)
            z = np.exp(2j * np.pi * f * run.ts)
            ax = spec.axes[axis]
            g16 = np.polyval(ax.nominal_num, z) / np.polyval(ax.nominal_den, z)
            err = np.max(np.abs(model.response(2 * np.pi * f) - g16) / np.abs(g16))
            err_txt = f"{err * 100:.3f} %" if parts.mode is False else "(not Eq. 16)"
            print(
                f"{axis:4s} {label:30s} {t_base * 1e3:9.2f} ms {t_clock:7.3f}s {t_fit:7.3f}s {t_fit / t_base:6.0f}x {t_ref:7.3f}s {t_total:7.3f}s  "
                f"{model.method:8s} {err_txt:>16s}"
            )
    print("goal (issue 4): FRF + fit under 1 s; the columns 'clock' and 'refine' are the steps around it")
    if args.seeds:
        accuracy(spec, args.axis or ["x", "y"], args.seeds)


def accuracy(spec, axes, seeds: int) -> None:
    from workbench.identify.axis import identify_axis
    from workbench.identify.sampled import continuous_from_discrete
    from workbench.ingest import from_simulated
    from workbench.machine.signals import frf_test_run
    from workbench.machine.simulator import Parts

    acc = spec.accelerometer
    f = np.linspace(2, 200, 2000)
    z = np.exp(2j * np.pi * f * spec.ts)
    print(f"\naccuracy, nominal dynamics with the sensors on, {seeds} seeds (truth: clock {acc.clock_offset_s * 1e3:g} ms, {acc.clock_drift_ppm:g} ppm)")
    print(f"{'axis':4s} {'seed':>4s} {'method':8s} {'max err vs Eq.16':>16s} {'pair f err':>10s} {'pair zeta err':>13s} {'offset err':>10s} {'drift err':>11s} {'wall':>6s}")
    for axis in axes:
        ax = spec.axes[axis]
        g16 = np.polyval(ax.nominal_num, z) / np.polyval(ax.nominal_den, z)
        true_pairs = [p for p in continuous_from_discrete(np.array(ax.nominal_num), np.array(ax.nominal_den), spec.ts).poles if p.imag > 0]
        for seed in range(seeds):
            _, sim = frf_test_run(spec, axis, parts=Parts(mode=False, lag=False, friction=False, cutting=False), seed=seed)
            t0 = time.perf_counter()
            m = identify_axis(from_simulated(sim), axis)
            wall = time.perf_counter() - t0
            err = np.max(np.abs(m.response(2 * np.pi * f) - g16) / np.abs(g16))
            pf = pz = "-"
            pairs = [r for r in m.poles if r.z.imag > 0]
            if axis == "x" and true_pairs and len(pairs) == 1:
                tp = true_pairs[0]
                pf = f"{(pairs[0].f_hz / (abs(tp) / (2 * np.pi)) - 1) * 100:+.3f} %"
                pz = f"{(pairs[0].zeta / (-tp.real / abs(tp)) - 1) * 100:+.3f} %"
            s = m.sampled
            off = f"{(s.offset_s - acc.clock_offset_s) * 1e9:+.1f} ns" if s else "-"
            dr = f"{s.drift_ppm - acc.clock_drift_ppm:+.5f} ppm" if s else "-"
            print(f"{axis:4s} {seed:4d} {m.method:8s} {err * 100:14.3f} % {pf:>10s} {pz:>13s} {off:>10s} {dr:>11s} {wall:5.1f}s")


if __name__ == "__main__":
    main()
