"""Long end-to-end cases (``-m slow``): an hour-long log, and clock accuracy over many seeds.
Their reduced versions run by default: test_ingest_roundtrip.py and test_clock.py."""

import numpy as np
import pytest

from workbench.feedrate.settings import BUTTERFLY_EXAMPLE_FEED
from workbench.ingest import from_simulated, read_run, write_run
from workbench.ingest.clock import estimate_clock
from workbench.machine import frf_test_command, simulate_run

pytestmark = pytest.mark.slow


def test_hour_long_log_round_trip_and_clock(spec, tmp_path):
    """1 h (1.8 M controller + 7.2 M accelerometer samples): block MCAP and Parquet round trips
    are exact, and the clock of the whole hour is found (drift over the hour: 72 ms)."""
    x = np.tile(frf_test_command(spec, "x").x_c, 60)
    cmd = {"x": x, "y": -0.5 * x}
    run = from_simulated(simulate_run(spec, cmd, seed=0, batch_size=30_000), desired_mm=cmd)
    for name in ("hour.mcap", "hour.parquet"):
        write_run(run, tmp_path / name)
        back = read_run(tmp_path / name)
        assert np.array_equal(back.t_s, run.t_s) and np.array_equal(back.accel_t_dev_s, run.accel_t_dev_s)
        assert all(np.array_equal(back.controller_columns()[k], v) for k, v in run.controller_columns().items())
        assert all(np.array_equal(back.accel_columns()[k], v) for k, v in run.accel_columns().items())
    c = estimate_clock(back)
    assert abs(c.offset_s - 0.0037) < 20e-6 and abs(c.drift_ppm - 20.0) < 0.05  # measured -1.4 us, -0.0006 ppm


@pytest.mark.parametrize("scenario", ["air", "machining"])
def test_butterfly_clock_over_seeds(spec, scenario):
    """The short, slow butterfly runs are the hard case: 8 seeds of each scenario (machining's
    strict xfail until issue 38: three periods of the 12 Hz mode off), the offset within
    0.1 ms and the drift within 3 of its own standard error (on reference machine v2 in air: 6.16 ppm
    at ±2.2, README; a fixed 5 ppm bar was v1's)."""
    from workbench.feedrate import curvature_limited
    from workbench.path.nurbs import butterfly

    prof = curvature_limited(butterfly(), ts=spec.ts, **BUTTERFLY_EXAMPLE_FEED)
    errors = []
    for scenario in (scenario,):
        for seed in range(10, 18):
            run = from_simulated(simulate_run(spec, prof.x_d, scenario=scenario, seed=seed))
            c = estimate_clock(run)
            errors.append((abs(c.offset_s - 0.0037), abs(c.drift_ppm - 20.0) / c.drift_std_ppm))
    off, drift_sigmas = np.array(errors).T
    assert off.max() < 0.1e-3 and drift_sigmas.max() < 3.0, (off.max(), drift_sigmas.max())
