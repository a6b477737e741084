"""The twin's feed-proportional harmonic features and its friction feature, off (the seed's twin) and on (issue 37).

The analyst's chain (Ĝx, Ĝy identified from the reference machine's own feed-chirp test, orders
6,7, as pipelines/butterfly_machining.toml does), machining on the butterfly, the physics-based and
the DT-based plans (E_max of the physics-based plan 80 % of the tolerance; the DT: the adaptive
margin), each point four times: the seed's twin, with ``feed_harmonics``, with
``friction_feature``, with both. The points: the reference machine at
the contest sweep's tolerances where the physics plan goes over (0.08, 0.10 mm) and the seed's
0.15 mm; the changed machines of ``pipelines/changed_machine.toml`` where the DT went over
(cutting harmonics x1.5 at 9000 rpm, friction x2) at 0.10 mm, with the reference's Ĝ.

For each run: cycle time, samples over the tolerance, the largest contour error, where the first
sample over is (s into the run), the windows whose plan exceeded its contour limit in prediction
(the LP's rows that could not be held) and the median feed over them: a plan that runs at the feed
limit while it predicts an error above its limit is one whose prediction does not fall when it
slows down (the seed's twin: its harmonics are an offset).

Run:  python benchmarks/bench_feed_harmonics.py [--workers 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REFERENCE = "datasets/machines/reference_machine.toml"
POINTS = [  # (machine file, tolerance mm)
    (REFERENCE, 0.08),
    (REFERENCE, 0.10),
    (REFERENCE, 0.15),
    ("datasets/machines/changed/cutting_x1_5.toml", 0.10),
    ("datasets/machines/changed/friction_x2.toml", 0.10),
]
_MODELS = None  # set in the parent before the workers fork
#: the twins compared: (label, feed_harmonics, friction_feature)
VARIANTS = [("seed's twin", False, False), ("feed harmonics", True, False), ("friction", False, True), ("both", True, True)]


def _one(job):
    machine, tol, feed_harmonics, friction = job
    import workbench.driver  # noqa: F401 - the pipeline steps installed
    from workbench.machine import load_machine
    from workbench.path.nurbs import ArcLengthPath, load_nurbs
    from workbench.pipeline.registry import call_step

    toolpath = REPO / "datasets" / "paths" / "butterfly_nurbs.json"
    spec = load_machine(REPO / machine)
    path = ArcLengthPath.from_nurbs(load_nurbs(toolpath))
    c = call_step("feedrate_comparison", str(REPO / machine), toolpath, _MODELS, scenario="machining", spindle_harmonics=[1, 2], methods=["physics", "dt"],
                  e_max_mm=0.8 * tol, tolerance_mm=tol, feed_harmonics=feed_harmonics, friction_feature=friction)  # fmt: skip
    out = {}
    for m in ("physics", "dt"):
        r, d = c.runs[m], c.metrics[m]
        over = np.flatnonzero(r.contour_mm > tol)
        feed = r.feed_mm_s(path.length_mm, spec.ts)
        n_w = c.settings["n_w"]
        ex = [x["window"] for x in r.contour_exceeded]
        # a plan j runs one window later (the look-ahead): its first n_w samples are window j + 1's
        ex_feed = [float(feed[(w + 1) * n_w: (w + 2) * n_w].mean()) for w in ex if (w + 2) * n_w <= feed.size]
        out[m] = {"time": d["cycle_time_s"], "over": d["tolerance_violation_samples"], "peak_um": 1e3 * float(r.contour_mm.max()),
                  "first_over_s": float(over[0] * spec.ts) if over.size else None, "rms_prediction_um": 1e3 * max(d["rms_prediction_error_mm"].values()), "exceeded": len(ex), "exceeded_feed": float(np.median(ex_feed)) if ex_feed else None,
                  "e_window_um": {k: 1e3 * v for k, v in r.extra.get("e_window_mm", {}).items()}}  # fmt: skip
    return job, out


def main() -> int:
    global _MODELS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    import workbench.driver  # noqa: F401
    from workbench.pipeline.registry import call_step

    models = []
    for a in "xy":
        run = call_step("frf_test_log", str(REPO / REFERENCE), axis=a, design="feed-chirp", duration_s=150.0)
        models.append(call_step("axis_model", run, axis=a, orders=[6, 7], band_hz=[2.0, 200.0]))
    _MODELS = models
    jobs = [(m, t, fh, fr) for m, t in POINTS for _, fh, fr in VARIANTS]
    with mp.get_context("fork").Pool(args.workers) as pool:
        results = dict(pool.map(_one, jobs))
    print("Ĝ identified from the reference machine's feed-chirp test (orders 6,7); machining; physics: E_max 80 % of the tolerance; DT: the adaptive margin")
    print("| machine, tolerance | physics-based | " + " | ".join(f"DT, {label}" for label, _, _ in VARIANTS) + " |")
    print("|---|---|" + "---|" * len(VARIANTS))

    def cell(r):
        first = f", first over at {r['first_over_s']:.3f} s" if r["first_over_s"] is not None else ""
        return f"{r['time']:.2f} s, {r['over']} over, {r['peak_um']:.0f} µm{first}"

    for m, t in POINTS:
        runs = [results[(m, t, fh, fr)] for _, fh, fr in VARIANTS]
        print(f"| {Path(m).stem}, {t:g} mm | {cell(runs[0]['physics'])} | " + " | ".join(cell(r["dt"]) for r in runs) + " |")
    print()
    print("The DT's largest RMS prediction error of an axis (µm); its plans that exceeded their window's contour limit in prediction: how many, and the median feed of the window each ran (mm/s); the window's limit (µm: min / median)")
    for m, t in POINTS:
        for label, fh, fr in VARIANTS:
            r = results[(m, t, fh, fr)]["dt"]
            ew = r["e_window_um"]
            feed = f"{r['exceeded_feed']:.1f}" if r["exceeded_feed"] is not None else "-"
            print(f"  {Path(m).stem}, {t:g} mm, {label:15}: prediction {r['rms_prediction_um']:5.1f} µm; {r['exceeded']:4d} plans, median feed {feed:>5} mm/s; limit {ew.get('min', float('nan')):.1f} / {ew.get('median', float('nan')):.1f} µm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
