"""Test signals: the swept-sine FRF test and command runs."""

import numpy as np
import pytest

from workbench.errors import SimulationInputError
from workbench.machine import frf_test_command, frf_test_run


def test_frf_chirp_sweeps_the_band_and_stays_bounded(spec):
    frf = spec.frf_test
    test = frf_test_command(spec, "x")
    assert test.t_s.size == round(frf.duration_s / spec.ts)
    assert test.f_hz[0] == pytest.approx(frf.f_start_hz)
    assert test.f_hz[-1] == pytest.approx(frf.f_stop_hz, rel=1e-3)
    assert np.all(np.diff(test.f_hz) > 0)
    amp_mm_s2 = frf.accel_amplitude_m_s2 * 1e3
    assert np.max(np.abs(test.x_c)) <= amp_mm_s2 / (2 * np.pi * frf.f_start_hz) ** 2
    # starts and ends at rest
    assert abs(test.x_c[0]) < 1e-12 and abs(test.x_c[-1]) < 1e-6
    # the acceleration of the position command (second difference) is the designed chirp
    # to within the stated leading-order error (< 1 %) plus the second difference's own droop
    # sinc^2(f Ts) (< 0.6 % below 20 Hz)
    a_cmd = np.diff(test.x_c, 2) / spec.ts**2
    mid = (test.f_hz[1:-1] > 3) & (test.f_hz[1:-1] < 20)
    err = a_cmd[mid] - test.accel_mm_s2[1:-1][mid]
    assert np.max(np.abs(err)) < 0.016 * amp_mm_s2
    assert np.max(np.abs(test.accel_mm_s2)) == pytest.approx(amp_mm_s2, rel=1e-3)


def test_frf_test_run_moves_only_the_tested_axis(spec):
    test, run = frf_test_run(spec, "y", duration_s=2.0, seed=4)
    assert run.meta["frf_test_axis"] == "y"
    np.testing.assert_array_equal(run.command_mm["x"], 0.0)
    np.testing.assert_array_equal(run.command_mm["y"], test.x_c)
    assert np.std(run.accel_m_s2["y"]) > 10 * np.std(run.accel_m_s2["x"])
    assert run.duration_s == pytest.approx(2.0)


def test_frf_bad_settings(spec):
    with pytest.raises(SimulationInputError, match="axis 'z' not in machine"):
        frf_test_command(spec, "z")
    with pytest.raises(SimulationInputError, match="duration_s: expected a positive number"):
        frf_test_command(spec, "x", duration_s=-1)
