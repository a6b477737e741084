"""Sweep throughput on Dask: a 40-point tolerance × toolpath sweep of closed-loop runs on 1 worker
and on 2 workers (a local cluster, one process per worker) on this machine, and the engine's
per-task overhead.

The grid: 20 tolerances (0.02–0.40 mm, E_max at 80 %) × 2 toolpaths (the butterfly scaled to a
tenth, 38 mm; a circle of radius 4 mm, an exact rational quadratic NURBS), the physics-based
closed loop on the reference machine (seed settings otherwise), each point a pipeline run through
the runner with a fresh step cache per configuration. Per-task overhead: the same 40 points again,
every step from the cache, on the Dask cluster and in one process without an engine: the
difference per point.

Run:  python benchmarks/bench_sweep.py [--points 40]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _write_paths(d: Path) -> list[Path]:
    src = json.loads((ROOT / "datasets" / "paths" / "butterfly_nurbs.json").read_text())
    small = dict(src, name="butterfly_tenth", description="the butterfly scaled by 0.1 (bench_sweep)", control_points=(np.array(src["control_points"]) * 0.1).tolist())
    r = 4.0
    w = np.sqrt(0.5)
    pts = [[r, 0], [r, r], [0, r], [-r, r], [-r, 0], [-r, -r], [0, -r], [r, -r], [r, 0]]
    circle = {"name": "circle_r4", "description": "circle of radius 4 mm (bench_sweep)", "source": "exact rational quadratic NURBS", "units": "mm", "degree": 2,
              "control_points": pts, "weights": [1, w, 1, w, 1, w, 1, w, 1], "knots": [0, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1, 1, 1]}  # fmt: skip
    out = []
    for doc in (small, circle):
        f = d / f"{doc['name']}.json"
        f.write_text(json.dumps(doc))
        out.append(f)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=40, help="grid points (tolerances × 2 toolpaths)")
    args = ap.parse_args()
    import workbench.driver  # noqa: F401 - the pipeline steps installed
    from workbench.pipeline.sweep import load_sweep, run_sweep

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        paths = _write_paths(d)
        (d / "loop.toml").write_text(
            '[pipeline]\nname = "loop"\n[steps.comparison]\nstep = "feedrate_comparison"\nparams.methods = ["physics"]\n'
            f'inputs.machine = "{ROOT / "datasets" / "machines" / "reference_machine.toml"}"\ninputs.toolpath = "{paths[0]}"\n'
            '[steps.report]\nstep = "feedrate_section"\ninputs.comparison = "comparison"\nparams.recording = "none"\n'
        )  # fmt: skip
        n_tol = max(1, args.points // 2)
        tols = np.round(np.linspace(0.02, 0.40, n_tol), 4)
        axis = ", ".join(f'{{ "comparison.tolerance_mm" = {t}, "comparison.e_max_mm" = {round(0.8 * t, 5)} }}' for t in tols)
        (d / "sweep.toml").write_text(
            f'[sweep]\nname = "bench"\npipeline = "loop.toml"\nmetrics = ["report.physics.cycle_time_s", "report.physics.max_contour_error_mm"]\n'
            f'[grid]\n"comparison.toolpath" = [{", ".join(json.dumps(str(p)) for p in paths)}]\ntolerance = [{axis}]\n'
        )  # fmt: skip
        sw = load_sweep(d / "sweep.toml")
        n = len(sw.points)
        print(f"{n} points: {len(paths)} toolpaths × {n_tol} tolerances, physics-based closed loop each")
        results = {}
        for w in (1, 2):
            t0 = time.perf_counter()
            res = run_sweep(sw, None, workers=w, cache_dir=d / f"cache{w}")
            wall = time.perf_counter() - t0
            ok = int((res.table["status"] == "ok").sum())
            results[w] = (wall, res)
            print(f"  {w} worker{'s' if w > 1 else ' '}: {wall:7.1f} s  {60 * n / wall:6.1f} runs/min  ({ok} of {n} ok; cluster start-up included)")
        a, b = results[1][1].table, results[2][1].table
        same = a.filter(like="m.").equals(b.filter(like="m."))
        print(f"  speed-up 2 workers / 1 worker: {results[1][0] / results[2][0]:.2f}x; same metrics: {same}")
        # per-task overhead: every step from the cache, on the engine and without it
        t0 = time.perf_counter()
        run_sweep(sw, None, serial=True, cache_dir=d / "cache1")
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = run_sweep(sw, None, workers=1, cache_dir=d / "cache1")
        engine = time.perf_counter() - t0
        per_point = float(res.table["wall_s"].median())
        print(f"  all from the cache: serial {serial:.2f} s, Dask 1 worker {engine:.2f} s (cluster start-up included): "
              f"{1e3 * (engine - serial) / n:.0f} ms of engine per task; a cached point itself takes {1e3 * per_point:.0f} ms")  # fmt: skip
        t0 = time.perf_counter()
        from workbench.pipeline.sweep import _client

        client, cluster = _client(None, 1, True, None)
        client.close()
        cluster.close()
        print(f"  local cluster start and stop (1 worker process): {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
