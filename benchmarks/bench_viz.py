"""Time and size of a Rerun recording of an hour-long run log (issue 8).

The run: ``bench_ingest.make_run`` (1 hour of the reference machine, both axes moving, controller
stream at 500 Hz with desired, command and encoder positions, the accelerometers at 2 kHz).
:func:`workbench.viz.recording.run_log_recording` with every channel (positions, errors, contour
error from the desired path, feed, the measured path as points colored by contour error, the
accelerometers), the clock estimate given (as ``workbench view`` does; its own time is printed
apart). Goal: under 10 s for the hour. Baseline in the same process: writing the same run as block
MCAP (``workbench.ingest.write_run``).

Run:  python benchmarks/bench_viz.py [--minutes 60]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from bench_ingest import make_run  # same directory: run as `python benchmarks/bench_viz.py`


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    args = ap.parse_args()

    from workbench.ingest import write_run
    from workbench.ingest.clock import estimate_clock
    from workbench.viz.recording import run_log_recording

    t0 = time.perf_counter()
    run = make_run(args.minutes)
    print(f"run: {args.minutes:g} min, {run.t_s.size / 1e6:.2f} M controller + {run.accel_t_dev_s.size / 1e6:.2f} M accelerometer samples (made in {time.perf_counter() - t0:.1f} s)")
    t0 = time.perf_counter()
    clock = estimate_clock(run)
    t_clock = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        size = run_log_recording(run, Path(tmp) / "run.rrd", clock=clock)
        t_rrd = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_run(run, Path(tmp) / "run.mcap")
        t_mcap = time.perf_counter() - t0
        mcap_mb = (Path(tmp) / "run.mcap").stat().st_size / 1e6
    print(f"  {'what':<34}{'time (s)':>9}{'size (MB)':>11}{'x MCAP':>8}")
    print(f"  {'Rerun recording (all channels)':<34}{t_rrd:>9.2f}{size / 1e6:>11.1f}{t_rrd / t_mcap:>8.2f}")
    print(f"  {'block MCAP write (baseline)':<34}{t_mcap:>9.2f}{mcap_mb:>11.1f}{1.0:>8.2f}")
    print(f"  {'clock estimate (workbench view)':<34}{t_clock:>9.2f}")
    print(f"goal: the recording of an hour under 10 s: {'met' if t_rrd * 60 / args.minutes < 10 else 'not met'} ({t_rrd * 60 / args.minutes:.1f} s per hour)")


if __name__ == "__main__":
    main()
