"""Identification of the full machine (friction, modes, lag, noisy sensors) against its truth (issue 20).

For each machine (the reference machine v2 and datasets/machines/compliant_gantry.toml) and axis:
the seed's plain chirp (the machine file's [frf_test] with design "chirp") and the feed-chirp (the
chirp riding on a constant feed), both simulated with every part on, over ``--seeds`` noise seeds,
identified at orders 6,7 (the truth's order is 7). Printed per seed and as the worst over the seeds:

- ``err 2-100``: ``||G - G_true|| / ||G_true||`` over 2-100 Hz (2000 points), G_true the machine's
  true linear dynamics of the axis (nominal x mode x lag, ZOH-sampled; the log's metadata);
- ``err coh``: the same over the FRF's points of 2-200 Hz with coherence >= 0.9, and ``coh>=0.9``
  the share of 2-200 Hz those points are;
- the structural mode (the model's pole nearest the true one): frequency and damping errors;
- the static gain's error (feed-chirp: measured by the encoders and held in the fit; plain chirp: free);
- ``noise``: the model's distance to the FRF in standard errors, RMS (1: within the noise; feed-chirp only).

Targets (issue 20): coherence >= 0.9 on >= 80 % of 2-200 Hz; err 2-100 and err coh <= 3 %; mode
frequency within 1 %, damping within 10 %; static gain within 0.5 %.
Run:  python benchmarks/bench_identify_truth.py [--seeds 8] [--duration-s 150]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MACHINES = {"reference v2": REPO / "datasets" / "machines" / "reference_machine.toml", "compliant_gantry": REPO / "datasets" / "machines" / "compliant_gantry.toml"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--duration-s", type=float, default=150.0, help="feed-chirp test length (the plain chirp keeps its file's)")
    ap.add_argument("--orders", default="6,7")
    args = ap.parse_args()
    orders = tuple(int(v) for v in args.orders.split(","))

    from workbench.identify.axis import identify_axis
    from workbench.ingest.simulated import simulated_frf_log
    from workbench.machine import load_machine

    print(f"orders {orders[0]},{orders[1]}, {args.seeds} noise seeds, every part of each machine on")
    head = f"{'machine':17s} {'axis':4s} {'test':10s} {'seed':>4s} {'err 2-100':>9s} {'err coh':>8s} {'coh>=0.9':>8s} {'mode f':>8s} {'mode ζ':>8s} {'gain':>9s} {'noise':>6s} {'wall':>6s}"
    worst_rows = []
    for mname, path in MACHINES.items():
        spec = load_machine(path)
        designs = {
            "chirp": (replace(spec.frf_test, design="chirp", duration_s=60.0), 60.0),
            "feed-chirp": (replace(spec.frf_test, design="feed-chirp"), args.duration_s),
        }
        print(f"\n{mname}: {spec.source} (sha256 {spec.sha256[:12]}); plain chirp 60 s, feed-chirp {args.duration_s:g} s "
              f"({designs['feed-chirp'][0].feed_mm_s:g} mm/s, {designs['feed-chirp'][0].stroke_mm:g} mm strokes, chirp velocity "
              f"{designs['feed-chirp'][0].chirp_velocity_mm_s:g} mm/s)")
        print(head)
        for axis in spec.axes:
            for dname, (test, duration) in designs.items():
                rows = []
                for seed in range(args.seeds):
                    log = simulated_frf_log(spec, axis, seed=seed, duration_s=duration, test=test)
                    t0 = time.perf_counter()
                    m = identify_axis(log, axis, orders=orders)
                    wall = time.perf_counter() - t0
                    t = m.truth
                    r = (
                        t["err_2_100"],
                        t.get("err_coherent", np.nan),
                        t.get("coherent_share", 0.0),
                        t.get("mode_hz_err", np.nan),
                        t.get("mode_damping_err", np.nan),
                        t["static_gain_err"],
                        m.noise_ratio_rms,
                    )
                    rows.append(r)
                    print(f"{mname:17s} {axis:4s} {dname:10s} {seed:4d} {fmt(r)} {wall:5.1f}s")
                a = np.array(rows)
                worst = (np.nanmax(a[:, 0]), np.nanmax(a[:, 1]), np.nanmin(a[:, 2]), a[np.nanargmax(np.abs(a[:, 3])), 3], a[np.nanargmax(np.abs(a[:, 4])), 4],
                         a[np.nanargmax(np.abs(a[:, 5])), 5], np.nanmax(a[:, 6]) if np.isfinite(a[:, 6]).any() else np.nan)
                worst_rows.append((mname, axis, dname, worst))
    print(f"\nworst over the {args.seeds} seeds (coherence: the lowest share; errors: the largest)")
    print(head.replace(" seed", "     ").removesuffix("   wall"))
    for mname, axis, dname, w in worst_rows:
        print(f"{mname:17s} {axis:4s} {dname:10s} {'':4s} {fmt(w)}")
    print("targets: coh>=0.9 on >= 80 %; err 2-100 and err coh <= 3 %; mode f within 1 %, ζ within 10 %; static gain within 0.5 %")


def fmt(r) -> str:
    e, ec, share, fe, ze, ge, nz = r

    def pct(v, d=2):
        return f"{v * 100:+.{d}f} %" if np.isfinite(v) else "-"

    return (f"{e * 100:8.2f}% {ec * 100:7.2f}% {share * 100:7.0f}% {pct(fe, 3):>8s} {pct(ze, 1):>8s} {pct(ge, 3):>9s} "
            f"{(f'{nz:.2f}' if np.isfinite(nz) else '-'):>6s}")


if __name__ == "__main__":
    main()
