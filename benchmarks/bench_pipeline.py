"""What the step cache saves, and what the runner costs, on pipelines/identify.toml.

In one process, with a fresh cache in a temporary folder:

- cold: every step computed (the baseline);
- warm: the same pipeline again: every step from the cache, the report rewritten;
- one parameter: ``--set scan_y.max_order=6``: that scan and the section recomputed;
- warm again, as `workbench run` in a new process (imports and code hashing included);
- runner overhead: the run's wall time less the sum of the steps' own wall times (hashing inputs,
  cache stores and loads, the report).

Run:  python benchmarks/bench_pipeline.py [--pipeline pipelines/identify.toml]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "identify.toml"))
    ap.add_argument("--set", dest="change", default="scan_y.max_order=6", help="the one-parameter change timed")
    args = ap.parse_args()

    import workbench.driver  # noqa: F401 - the pipeline steps installed
    from workbench.pipeline import load_pipeline, run_pipeline

    with tempfile.TemporaryDirectory() as d:
        out, cache = Path(d) / "report", Path(d) / "cache"
        rows = []
        for label, overrides in (("cold (baseline)", ()), ("warm, unchanged", ()), (f"--set {args.change}", (args.change,))):
            t0 = time.perf_counter()
            result = run_pipeline(load_pipeline(args.pipeline, overrides=overrides), out, cache_dir=cache)
            wall = time.perf_counter() - t0
            steps = sum(o.wall_s for o in result.outcomes)
            rows.append((label, wall, len(result.computed), len(result.outcomes), wall - steps))
        # the same warm run as a user starts it: a new process (imports, code hashing) through the CLI
        import subprocess
        import sys

        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "workbench", "run", args.pipeline, "--out", str(out), "--cache-dir", str(cache)], check=True, capture_output=True)
        rows.append(("warm, `workbench run` (new process)", time.perf_counter() - t0, 0, len(result.outcomes), float("nan")))
        cache_mb = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file()) / 1e6
        report_kb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e3
    base = rows[0][1]
    print(f"pipeline {args.pipeline}")
    print(f"{'run':38s} {'wall':>8s} {'x cold':>8s} {'computed':>9s} {'runner overhead':>16s}")
    for label, wall, computed, total, over in rows:
        over_s = f"{over:15.2f}s" if over == over else f"{'-':>16s}"
        print(f"{label:38s} {wall:7.2f}s {wall / base:7.3f}x {computed:4d} of {total:<3d} {over_s}")
    print(f"cache {cache_mb:.1f} MB, report {report_kb:.0f} kB")


if __name__ == "__main__":
    main()
