"""Where the machining peak comes from, and why no plan avoids it (issue 37).

The analyst's chain on the reference machine (Ĝx, Ĝy identified from the machine's own feed-chirp
test, orders 6,7, as pipelines/butterfly_machining.toml does), the machining comparison at the
seed's settings (tolerance 0.15 mm; ``--tolerance`` for another) with physics, DT and the oracle.
For each run: where its largest contour error is (sample, time, place on the path, the feed
there), the twin's prediction error there, and the run's commands replayed on the machine with one
part of it switched off at a time (cutting, friction, the structural mode, the lag; the same seed
and run conditions), so that the part each contributes at that sample shows. Then, for the DT run,
the windows whose plan exceeded the window's contour limit in prediction at the start of the path,
and the feed there: a plan that runs at the feed limit while it predicts an error above its limit
is one whose prediction does not fall when it slows down.

Run:  python benchmarks/bench_peak.py [--tolerance 0.15] [--machine datasets/machines/reference_machine.toml]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tolerance", type=float, default=0.15, help="mm (E_max of the physics-based plan: 80 %% of it)")
    ap.add_argument("--machine", default=str(REPO / "datasets" / "machines" / "reference_machine.toml"))
    args = ap.parse_args()

    from workbench.feedrate.plant import SimulatedPlant
    from workbench.machine import Parts, load_machine
    from workbench.path.distance import PathDistance
    from workbench.path.nurbs import ArcLengthPath, load_nurbs
    import workbench.driver  # noqa: F401 - the pipeline steps installed
    from workbench.pipeline.registry import call_step

    toolpath = REPO / "datasets" / "paths" / "butterfly_nurbs.json"
    spec = load_machine(args.machine)
    path = ArcLengthPath.from_nurbs(load_nurbs(toolpath))
    models = []
    for a in "xy":
        run = call_step("frf_test_log", args.machine, axis=a, design="feed-chirp", duration_s=150.0)
        models.append(call_step("axis_model", run, axis=a, orders=[6, 7], band_hz=[2.0, 200.0]))
    tol = args.tolerance
    c = call_step("feedrate_comparison", args.machine, toolpath, models, scenario="machining", spindle_harmonics=[1, 2], methods=["physics", "dt", "oracle"], e_max_mm=0.8 * tol, tolerance_mm=tol)
    dist = PathDistance(path)
    print(f"machining, tolerance {tol:g} mm, Ĝ identified from the feed-chirp test (orders 6,7)")
    seeds = {"physics": 0, "dt": 1, "oracle": 1}  # run_comparison's plant seeds
    for m in ("physics", "dt", "oracle"):
        r, d = c.runs[m], c.metrics[m]
        e = r.contour_mm
        k = int(np.argmax(e))
        feed = r.feed_mm_s(path.length_mm, spec.ts)
        pred = r.x_enc - r.x_pred
        print(f"{m}: {d['cycle_time_s']:.2f} s, {d['tolerance_violation_samples']} over; largest contour error {e.max() * 1e3:.1f} µm at sample {k} "
              f"(t {k * spec.ts:.2f} s, {r.p[k] * path.length_mm:.1f} mm along the {path.length_mm:.1f} mm path, feed {feed[k]:.1f} mm/s); "
              f"its servo prediction's error there x {pred[k, 0] * 1e3:+.1f} µm, y {pred[k, 1] * 1e3:+.1f} µm (RMS over the run {np.sqrt(np.mean(pred[:, 0] ** 2)) * 1e3:.1f}, {np.sqrt(np.mean(pred[:, 1] ** 2)) * 1e3:.1f})")
        for off in ((), ("cutting",), ("friction",), ("mode",), ("lag",), ("cutting", "friction"), ("cutting", "friction", "mode", "lag")):
            plant = SimulatedPlant(spec, scenario="machining", seed=seeds[m], parts=Parts().without(*off) if off else None)
            plant.reset({"x": r.x_c[0, 0], "y": r.x_c[0, 1]})
            out = plant.step({"x": r.x_c[:, 0], "y": r.x_c[:, 1]})
            ee = dist(np.column_stack([out["x"], out["y"]]))
            print(f"   its commands replayed, {('without ' + ' and '.join(off)) if off else 'the machine whole':<50}: {ee[k] * 1e3:6.1f} µm at that sample (largest {ee.max() * 1e3:6.1f} µm, sample {int(np.argmax(ee))})")
    r = c.runs["dt"]
    feed = r.feed_mm_s(path.length_mm, spec.ts)
    first = [x for x in r.contour_exceeded if x["window"] < 10]
    print("DT: the first windows whose plan exceeds the window's contour limit in prediction (window: predicted / limit, µm; the feed over that window, mm/s)")
    for x in first:
        w = x["window"]
        print(f"   {w:3d}: {x['predicted_mm'] * 1e3:6.1f} / {x['limit_mm'] * 1e3:5.1f}; feed {feed[w * 30:(w + 1) * 30].mean():5.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
