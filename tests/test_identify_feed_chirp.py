"""Identification of a machine with friction: the feed-chirp test, its windowed FRF, the truth check.

Known answers: the windowed FRF of a known discrete system (exact without noise; its standard error
calibrated with noise); the static gain of a machine whose gain is not 1; the identified models of
the full reference machine (v2: structural modes, lag, Coulomb friction, noisy sensors, its own
accelerometer clock) and of a machine of this project's own (datasets/machines/compliant_gantry.toml)
against their true linear dynamics, which an independent construction (tests/reference_sim.py,
scipy's ZOH) confirms.
"""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import cont2discrete, lfilter

from workbench.catalog import DATASETS_DIR
from workbench.errors import IdentificationError, MachineFileError, SimulationInputError
from workbench.identify.axis import identify_axis, measure_static_gain, reversals
from workbench.identify.frf import estimate_frf_windows, second_difference
from workbench.identify.model_io import load_model, save_model
from workbench.identify.tffit import discrete_response, padded_numerator
from workbench.ingest import read_run, write_run
from workbench.ingest.simulated import frf_test_spec, simulated_frf_log
from workbench.machine import load_machine
from workbench.machine.signals import frf_test_command
from workbench.machine.simulator import Parts
from workbench.machine.spec import parse_machine

SPEC = load_machine()
OTHER = load_machine(DATASETS_DIR / "machines" / "compliant_gantry.toml")
FEED = frf_test_spec(SPEC, design="feed-chirp")
#: the targets of the identification of a real machine (issue 20)
TARGETS = {"err": 0.03, "mode_hz": 0.01, "mode_damping": 0.10, "static_gain": 0.005}


def run_cli(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "workbench", *map(str, argv)], capture_output=True, text=True, cwd=cwd)


def _machine_dict(path):
    import tomllib

    return tomllib.loads(path.read_text())


# -- the test signal ----------------------------------------------------------------------------------
def test_feed_chirp_command_keeps_the_axis_moving_one_way_in_every_window():
    cmd = frf_test_command(SPEC, "x", duration_s=150.0, test=FEED)
    ts = SPEC.ts
    assert cmd.design == "feed-chirp" and len(cmd.windows) == FEED.strokes(150.0) == 11
    assert cmd.x_c.size * ts == pytest.approx(FEED.length_s(150.0), abs=2 * ts)
    v = np.diff(cmd.x_c) / ts
    acc_c = second_difference(cmd.x_c, ts)  # acc_c[k]: at sample k + 1
    for i, (a, b) in enumerate(cmd.windows):
        vw = v[a : b - 1]
        sign = 1 if i % 2 == 0 else -1
        # the feed plus the chirp's velocity (at most chirp_velocity_mm_s, and a little for the fades)
        assert np.all(sign * vw > FEED.feed_mm_s - 1.2 * FEED.chirp_velocity_mm_s), i
        assert np.all(sign * vw < FEED.feed_mm_s + 1.2 * FEED.chirp_velocity_mm_s), i
        # from the piece's start (settle_s after the turnaround) to the next turnaround
        assert (b - a) * ts == pytest.approx(FEED.stroke_s - FEED.pre_settle_s, abs=ts)
        assert np.all(np.abs(acc_c[a - 1 : a + 1]) < 0.2) and np.all(np.abs(acc_c[b - 4 : b - 2]) < 1e-3), i  # the input ~0 at both ends (mm/s²; the sweep: >= 12)
    # the sweep covers the band, at full amplitude (the commanded acceleration within the axis limit)
    f = cmd.f_hz[np.isfinite(cmd.f_hz)]
    assert f.min() == pytest.approx(FEED.f_start_hz, rel=1e-9) and f.max() == pytest.approx(FEED.f_stop_hz, rel=1e-3)
    acc = second_difference(cmd.x_c, ts)
    assert np.abs(acc).max() < 1.05 * FEED.accel_amplitude_m_s2 * 1e3
    assert cmd.x_c.min() > -1.0 and cmd.x_c.max() < FEED.stroke_mm + FEED.feed_mm_s * FEED.turn_s
    # the log records the windows
    assert cmd.log_extra["frf_design"] == "feed-chirp" and cmd.log_extra["frf_windows"].count(":") == 11


def test_the_plain_chirp_is_unchanged_by_the_designs():
    """The seed's chirp stays the default of a file without the new keys, sample for sample."""
    a = frf_test_command(SPEC, "x", duration_s=8.0)
    b = frf_test_command(SPEC, "x", duration_s=8.0, test=replace(SPEC.frf_test, design="chirp", feed_mm_s=3.0))
    assert a.design == "chirp" and a.windows == () and np.array_equal(a.x_c, b.x_c)
    t = a.t_s
    rate = np.log(200.0 / 2.0) / 8.0
    omega = 2 * np.pi * 2.0 * np.exp(rate * t)
    mid = (t > 1.0) & (t < 7.0)  # outside the fades
    phi = 2 * np.pi * 2.0 / rate * np.expm1(rate * t)
    assert np.allclose(a.x_c[mid], -1e3 * np.sin(phi[mid]) / omega[mid] ** 2, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "change, key",
    [
        ({"design": "sine"}, "frf_test.design"),
        ({"design": "feed-chirp", "chirp_velocity_mm_s": 25.0}, "frf_test.chirp_velocity_mm_s"),
        ({"design": "feed-chirp", "stroke_mm": 50.0}, "frf_test.stroke_mm"),
        ({"design": "feed-chirp", "duration_s": 5.0}, "frf_test.duration_s"),
        ({"design": "feed-chirp", "feed_mm_s": -1.0}, "frf_test.feed_mm_s"),
        ({"design": "feed-chirp", "settel_s": 1.0}, "frf_test.settel_s"),
    ],
)
def test_a_feed_chirp_that_cannot_run_is_refused_naming_the_key(change, key):
    d = _machine_dict(DATASETS_DIR / "machines" / "reference_machine.toml")
    d["frf_test"].update(change)
    with pytest.raises(MachineFileError) as exc:
        parse_machine(d, label="m.toml")
    assert str(exc.value).startswith(f"m.toml: {key}:") and "\n" not in str(exc.value)


def test_cli_simulate_frf_refuses_a_chirp_faster_than_the_feed_and_writes_nothing(tmp_path):
    out = tmp_path / "new" / "dir"
    proc = run_cli("simulate", "frf", "--design", "feed-chirp", "--chirp-velocity-mm-s", "30", "--out", out)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith("error: --chirp-velocity-mm-s: 30 mm/s is not below the feed")
    assert not (tmp_path / "new").exists()


def test_cli_simulate_frf_creates_its_folder_and_identify_reads_it_back(tmp_path):
    out = tmp_path / "a" / "b"
    proc = run_cli("simulate", "frf", "--axis", "y", "--duration-s", "8", "--format", "parquet", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["frf_y.accel.parquet", "frf_y.parquet"]
    run = read_run(out / "frf_y.parquet")
    assert run.meta.extra["frf_design"] == "chirp" and json.loads(run.meta.extra["truth_den"])[0] == 1.0
    # again: the files exist, nothing is replaced without --force
    before = (out / "frf_y.parquet").read_bytes()
    proc = run_cli("simulate", "frf", "--axis", "y", "--duration-s", "8", "--format", "parquet", "--out", out)
    assert proc.returncode == 2 and "exists; use --force" in proc.stderr
    assert (out / "frf_y.parquet").read_bytes() == before


@pytest.mark.parametrize("encoding", ["block", "sample"])
def test_a_log_whose_accelerometer_clock_runs_ahead_is_written_to_mcap_and_read_back(tmp_path, encoding):
    """compliant_gantry's accelerometer clock is 5 ms ahead: its stamps start before 0."""
    log = simulated_frf_log(OTHER, "y", duration_s=20.0, test=replace(OTHER.frf_test, design="chirp"))
    assert log.accel_t_dev_s[0] < 0
    path = tmp_path / "ahead.mcap"
    write_run(log, path, format="mcap", encoding=encoding)
    back = read_run(path)
    assert np.array_equal(back.accel_t_dev_s, log.accel_t_dev_s) and np.array_equal(back.t_s, log.t_s)
    assert np.array_equal(back.accel_m_s2["y"], log.accel_m_s2["y"]) and back.meta.extra == log.meta.extra


# -- the windowed FRF -----------------------------------------------------------------------------------
def _known_system_test(noise: float, seed: int = 0):
    """The feed-chirp's commanded acceleration through the true x axis of the reference machine (a
    discrete system at Ts), plus white noise."""
    from workbench.machine import true_linear_model

    cmd = frf_test_command(SPEC, "x", duration_s=100.0, test=FEED)
    g = true_linear_model(SPEC.axes["x"], SPEC.ts)
    num, den = g.num, g.den
    u = second_difference(cmd.x_c, SPEC.ts) * 1e-3
    y = lfilter(padded_numerator(num, den), den, u) + noise * np.random.default_rng(seed).standard_normal(u.size)
    windows = [(a - 1, b - 1) for a, b in cmd.windows]
    return u, y, windows, num, den


def test_the_windowed_frf_of_a_known_system_is_exact_without_noise():
    u, y, windows, num, den = _known_system_test(0.0)
    frf = estimate_frf_windows(u, y, SPEC.ts, windows)
    band = frf.band(2.0, 200.0)
    g = discrete_response(num, den, SPEC.ts, frf.omega[band])
    err = np.abs(frf.h1[band] - g) / np.abs(g)
    # what the design leaves: the ringing of the 12 Hz mode carried into a window or cut at its end
    assert np.sqrt(np.mean(err**2)) < 2e-3 and np.percentile(err, 99) < 1e-2
    # the local model behind the noise estimate does not follow the sharpest part of the 12 Hz peak:
    # there the coherence reads a little low (a conservative error), everywhere else it is 1
    assert np.mean(frf.coherence[band] > 0.999) > 0.97 and frf.coherence[band].min() > 0.9


def test_the_windowed_frf_standard_error_is_calibrated():
    """|H - G|^2 / std^2 of a complex Gaussian error is exponential: median ln 2, mean 1."""
    u, y, windows, num, den = _known_system_test(0.05, seed=4)
    frf = estimate_frf_windows(u, y, SPEC.ts, windows)
    band = frf.band(2.0, 200.0)
    g = discrete_response(num, den, SPEC.ts, frf.omega[band])
    ratio = np.abs(frf.h1[band] - g) ** 2 / frf.std[band] ** 2
    assert 0.55 < np.median(ratio) < 0.85 and 0.8 < np.mean(ratio) < 1.25


def test_the_static_gain_is_measured_by_the_encoders():
    """A machine whose x gain is 0.98 (its Eq. 16 numerator scaled): the encoders say so at constant feed."""
    d = _machine_dict(DATASETS_DIR / "machines" / "reference_machine.toml")
    d["axis"]["x"]["nominal_num"] = [0.98 * v for v in d["axis"]["x"]["nominal_num"]]
    spec = parse_machine(d, label="gain.toml")
    log = simulated_frf_log(spec, "x", duration_s=60.0, test=frf_test_spec(spec, design="feed-chirp"))
    truth = float(log.meta.extra["truth_static_gain"])
    assert truth == pytest.approx(0.98 * 1.0, rel=2e-3)
    windows = [tuple(int(v) for v in w.split(":")) for w in log.meta.extra["frf_windows"].split(",")]
    g = measure_static_gain(log, "x", windows)
    assert abs(g["gain"] / truth - 1) < 1e-4 and g["std"] < 1e-4


# -- against the truth ----------------------------------------------------------------------------------
def _independent_truth(spec, axis):
    """The true linear axis built without python-control (tests/reference_sim.py), ZOH-sampled by scipy."""
    from reference_sim import axis_model

    a, b, c, d = axis_model(spec.axes[axis], spec.ts)
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), spec.ts, method="zoh")
    return lambda omega: np.array([(cd @ np.linalg.solve(np.exp(1j * w * spec.ts) * np.eye(ad.shape[0]) - ad, bd) + dd)[0, 0] for w in omega])


def _check(model, spec, axis, *, coherence_share: float | None):
    t = model.truth
    assert t is not None
    # the metadata's truth is the independently built one
    w = 2 * np.pi * np.linspace(2.0, 200.0, 50)
    assert np.allclose(discrete_response(t["num"], t["den"], spec.ts, w), _independent_truth(spec, axis)(w), rtol=1e-7, atol=1e-9)
    assert t["err_2_100"] < TARGETS["err"] and t["err_coherent"] < TARGETS["err"], t
    assert abs(t["mode_hz_err"]) < TARGETS["mode_hz"] and abs(t["mode_damping_err"]) < TARGETS["mode_damping"], t
    assert abs(t["static_gain_err"]) < TARGETS["static_gain"] and abs(t["static_gain_measured_err"]) < TARGETS["static_gain"], t
    if coherence_share is not None:
        assert t["coherent_share"] >= coherence_share, t
    assert 0.8 < model.noise_ratio_rms < 1.3  # the model sits within the noise of the FRF
    assert any(line.startswith("friction:") and ", 0 of them inside" in line for line in model.limits)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_the_full_reference_machine_is_identified_within_the_targets(axis):
    """v2, every part on, seed 0 (the slow case: 8 seeds, benchmarks/bench_identify.py --feed-chirp)."""
    log = simulated_frf_log(SPEC, axis, seed=0, duration_s=150.0, test=FEED)
    model = identify_axis(log, axis, orders=(6, 7))
    assert model.design == "feed-chirp" and model.method == "frf" and model.frf.std is not None
    _check(model, SPEC, axis, coherence_share=0.8)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_a_machine_of_our_own_is_identified_within_the_targets(axis):
    """compliant_gantry.toml: other modes (18 Hz, ζ 0.015 on x; 45 Hz on y), lags, friction,
    encoders, a 1 kHz accelerometer 5 ms ahead. Its x responds weakly above 80 Hz, so the
    coherence there is lower (>= 0.9 on 43 % of the band at 150 s); the model still meets the targets."""
    log = simulated_frf_log(OTHER, axis, seed=0)
    model = identify_axis(log, axis, orders=(6, 7))
    _check(model, OTHER, axis, coherence_share=0.4 if axis == "x" else 0.8)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(1, 8))
@pytest.mark.parametrize("axis", ["x", "y"])
def test_the_full_reference_machine_over_noise_seeds(axis, seed):
    log = simulated_frf_log(SPEC, axis, seed=seed, duration_s=150.0, test=FEED)
    _check(identify_axis(log, axis, orders=(6, 7)), SPEC, axis, coherence_share=0.8)


def test_the_seeds_chirp_on_a_machine_with_friction_is_far_from_the_truth():
    """What the feed-chirp is for: the example log (plain chirp, v2) identified at the truth's order
    reverses thousands of times and misses the 2-100 Hz response by more than half."""
    model = identify_axis(read_run(DATASETS_DIR / "frf_x.mcap"), "x", orders=(6, 7))
    assert model.truth["err_2_100"] > 0.5
    rev = [line for line in model.limits if line.startswith("friction:")]
    assert rev and "reverses" in rev[0] and int(rev[0].split("reverses ")[1].split(" ")[0]) > 1000


def test_reversals_counts_sign_changes_of_the_motion():
    t = np.arange(5000) * SPEC.ts
    x = 5.0 * np.sin(2 * np.pi * 1.0 * t)  # 10 s at 1 Hz: a reversal at 0.25 s, then every 0.5 s
    r = reversals(x, SPEC.ts)
    assert r.size == 20 and np.allclose(np.diff(r) * SPEC.ts, 0.5, atol=0.02)
    assert reversals(np.round(x / 5.0 + 10.0 * t, 3), SPEC.ts).size == 0  # 1 mm at 1 Hz (6.3 mm/s) on a 10 mm/s feed: none


def test_the_model_file_keeps_the_design_the_truth_and_the_standard_errors(tmp_path):
    log = simulated_frf_log(SPEC, "y", seed=1, duration_s=60.0, test=FEED)
    model = identify_axis(log, "y", orders=(6, 7))
    path = save_model(model, tmp_path / "m.json")
    back = load_model(path)
    assert back.design == "feed-chirp" and back.limits == model.limits
    assert back.truth["err_2_100"] == pytest.approx(model.truth["err_2_100"]) and back.truth["num"] == model.truth["num"]
    assert back.static_gain_measured["gain"] == pytest.approx(model.static_gain_measured["gain"])
    assert np.allclose(back.frf.std, model.frf.std, equal_nan=True) and back.noise_ratio_rms == pytest.approx(model.noise_ratio_rms)


def test_identify_refuses_a_path_with_one_line_and_writes_nothing(tmp_path):
    proc = run_cli("identify", DATASETS_DIR / "butterfly_air.mcap", "--method", "frf", "--out", tmp_path / "m.json")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "not an identification test of axis x over 2-200 Hz" in proc.stderr
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(IdentificationError, match="not an identification test"):
        identify_axis(read_run(DATASETS_DIR / "butterfly_machining.mcap"), "y")


def test_cli_identify_prints_what_limited_the_fit_and_the_truth(tmp_path):
    log = simulated_frf_log(SPEC, "x", seed=0, duration_s=60.0, test=FEED)
    write_run(log, tmp_path / "feed_x.mcap")
    proc = run_cli("identify", tmp_path / "feed_x.mcap", "--orders", "6,7", "--out", tmp_path / "m.json", "--plot", "none")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for what in ("band:", "coherence:", "friction:", "clock:", "transients:"):
        assert f"    {what}" in out, what
    assert "static gain measured by the encoders at constant feed" in out
    assert "against the truth" in out and "structural mode: 12.0" in out


def test_a_feed_chirp_log_without_its_windows_is_refused():
    log = simulated_frf_log(SPEC, "x", seed=0, duration_s=60.0, test=FEED)
    meta = replace(log.meta, extra={k: v for k, v in log.meta.extra.items() if k != "frf_windows"})
    with pytest.raises(IdentificationError, match="without its analysis windows"):
        identify_axis(replace(log, meta=meta), "x", orders=(6, 7))
    with pytest.raises(IdentificationError, match="sampled-data refinement is for a plain chirp"):
        identify_axis(log, "x", orders=(6, 7), method="sampled")


def test_simulate_frf_parts_off_changes_the_truth_it_records():
    log = simulated_frf_log(SPEC, "x", parts=Parts(mode=False, lag=False), duration_s=8.0)
    den = json.loads(log.meta.extra["truth_den"])
    assert len(den) == 5 and "truth_mode_hz" not in log.meta.extra  # Eq. 16 alone
    assert np.allclose(den, SPEC.axes["x"].nominal_den, atol=1e-9)


def test_feed_chirp_problems_are_refused_by_the_command_builder_too():
    with pytest.raises(SimulationInputError, match="frf_test.stroke_mm"):
        frf_test_command(SPEC, "x", test=replace(FEED, stroke_mm=40.0))


def test_poles_the_data_do_not_place_are_said(tmp_path):
    """compliant_gantry's y swept from 5 Hz for 60 s: the fit parks poles on its stability bound near
    the Nyquist frequency, above the band, where no data hold the model; the limits say so, and the
    truth check's error above the band shows why it matters."""
    test = replace(OTHER.frf_test, f_start_hz=5.0)
    model = identify_axis(simulated_frf_log(OTHER, "y", duration_s=60.0, test=test), "y", orders=(6, 7))
    pinned = [line for line in model.limits if line.startswith("poles:")]
    assert pinned and "above the band, where no data hold the model" in pinned[0]
    assert model.truth["err_above_band"] > 1.0 and model.truth["err_2_100"] < TARGETS["err"]
    assert np.isfinite(model.truth["frf_err_2_100"])  # over the points the test reached (from 5 Hz)


def test_cli_simulate_frf_warns_where_the_axis_reverses_and_about_ignored_flags(tmp_path):
    proc = run_cli("simulate", "frf", "--axis", "x", "--design", "feed-chirp", "--chirp-velocity-mm-s", "15", "--duration-s", "30")
    assert proc.returncode == 0, proc.stderr
    assert "warning: axis x reverses" in proc.stderr and "inside the analysis windows" in proc.stderr
    proc = run_cli("simulate", "frf", "--axis", "x", "--duration-s", "2", "--feed-mm-s", "5")
    assert proc.returncode == 0 and "warning: --feed-mm-s only shape a feed-chirp test; this one is a chirp" in proc.stderr


def test_cli_output_folders_are_checked_before_the_work_and_created_after_it(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    proc = run_cli("simulate", "frf", "--axis", "x", "--duration-s", "2", "--out", f / "sub")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "is a file, not a directory" in proc.stderr
    proc = run_cli("identify", DATASETS_DIR / "frf_y.mcap", "--axis", "y", "--plot", "none", "--out", tmp_path / "new" / "m.json")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "new" / "m.json").is_file()


def test_the_order_scan_of_a_feed_chirp_fit_says_where_the_noise_floor_is():
    """Against a windowed H1 the relative error is the noise's (about 20 % here at every order that
    fits); the standard errors column reaches about 1 at the truth's order and not below it."""
    from workbench.identify.tffit import scan_orders

    log = simulated_frf_log(SPEC, "x", seed=0, duration_s=60.0, test=FEED)
    model = identify_axis(log, "x", orders=(6, 7))
    scan = scan_orders(model.frf, [(3, 4), (6, 7)], band_hz=(2.0, 200.0), weighting="auto", static_gain=model.static_gain_measured["gain"])
    assert scan.noise_ratio is not None and len(scan.noise_ratio) == 2
    assert scan.noise_ratio[0] > 2.0 and 0.8 < scan.noise_ratio[1] < 1.3
    assert "standard errors RMS" in scan.table()
