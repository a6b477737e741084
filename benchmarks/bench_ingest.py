"""Read throughput of an hour-long run log: block MCAP, per-sample MCAP, and Parquet (baseline).

The run: 1 hour of the reference machine, both axes moving (a 60 s swept-sine test repeated on x,
scaled on y), controller stream at 500 Hz (x_d, y_d, x_c, y_c, x_enc, y_enc, spindle) and the
accelerometers at 2 kHz (accel_x, accel_y): 1.8 M + 7.2 M samples. It is written once in each
layout, then read back:

- MCAP, block encoding and per-sample encoding: ``workbench.ingest.read_run`` (decode, unit
  conversion, validation: what every command does);
- Parquet baseline: ``pyarrow.parquet.read_table`` of the two tables and ``to_numpy`` of every
  column, in the same process (no validation).

Samples/s counts rows of both streams (9.0 M per hour). Goal (issue 3): block MCAP at least half
the Parquet speed. Run:  python benchmarks/bench_ingest.py [--minutes 60] [--repeat 3] [--no-sample]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def best_of(repeat, fn):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def make_run(minutes: float):
    from workbench.ingest import from_simulated
    from workbench.machine import frf_test_command, load_machine, simulate_run

    spec = load_machine()
    test = frf_test_command(spec, "x")
    reps = int(np.ceil(minutes * 60 / 60.0))
    n = int(round(minutes * 60 / spec.ts))
    x = np.tile(test.x_c, reps)[:n]
    cmd = {"x": x, "y": -0.5 * x}
    sim = simulate_run(spec, cmd, seed=0, batch_size=30_000)
    return from_simulated(sim, desired_mm=cmd, test="bench")


def main() -> None:
    import pyarrow.parquet as pq

    from workbench.ingest import read_run, write_run

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-sample", action="store_true", help="skip the per-sample MCAP (slow to write and read)")
    args = parser.parse_args()

    t0 = time.perf_counter()
    run = make_run(args.minutes)
    n_rows = run.t_s.size + run.accel_t_dev_s.size
    print(f"run: {args.minutes:g} min, {run.t_s.size:,} controller + {run.accel_t_dev_s.size:,} accelerometer samples "
          f"({n_rows:,} rows, {len(run.controller_columns())} + {len(run.accel_columns())} channels); simulated in {time.perf_counter() - t0:.1f} s")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        layouts = [("MCAP block", d / "run.mcap", {"encoding": "block"}), ("Parquet", d / "run.parquet", {})]
        if not args.no_sample:
            layouts.insert(1, ("MCAP per-sample", d / "run_s.mcap", {"encoding": "sample"}))
        sizes = {}
        for name, path, kw in layouts:
            t0 = time.perf_counter()
            files = write_run(run, path, **kw)
            sizes[name] = sum(f.stat().st_size for f in files)
            print(f"  wrote {name:<16} {sizes[name] / 1e6:8.1f} MB in {time.perf_counter() - t0:6.1f} s")

        def read_parquet():
            out = {}
            for p in (d / "run.parquet", d / "run.accel.parquet"):
                table = pq.read_table(p)
                out.update({c: table.column(c).to_numpy() for c in table.column_names})
            return out

        results = {}
        t_pq, arrays = best_of(args.repeat, read_parquet)
        results["Parquet"] = t_pq
        for name, path, _ in layouts:
            if name == "Parquet":
                continue
            t, back = best_of(1 if "per-sample" in name else args.repeat, lambda p=path: read_run(p))
            assert np.array_equal(back.accel_m_s2["x"], arrays["accel_x_m_s2"]) and np.array_equal(back.t_s, arrays["t_s"])
            results[name] = t
        print(f"\nread (best of {args.repeat}; per-sample once), same arrays from every layout:")
        for name, t in results.items():
            ratio = t_pq / t
            print(f"  {name:<16} {t:7.3f} s  {n_rows / t / 1e6:7.2f} M samples/s  {sizes[name] / 1e6:7.1f} MB  speed vs Parquet {ratio:5.2f}x")
        ok = results["MCAP block"] <= 2 * t_pq
        print(f"\ngoal: block MCAP at least half the Parquet speed: {'met' if ok else 'NOT met'} ({t_pq / results['MCAP block']:.2f}x)")


if __name__ == "__main__":
    main()
