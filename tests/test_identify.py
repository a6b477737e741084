"""Identification: FRF estimation, TF fitting, the sampled-data refinement, model files, the CLI.

Known answers: FRFs of known systems fitted back; the sampled-data model against the simulator
itself; its Jacobian against finite differences; the identified models of the reference machine
(nominal dynamics, sensors on) against Eq. 16 of its machine file.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from workbench.errors import IdentificationError, ModelFileError
from workbench.identify.axis import encoder_prediction_rms, identify_axis
from workbench.identify.frf import Frf, estimate_frf
from workbench.identify.model_io import load_model, save_model
from workbench.identify.sampled import SampledData, _Problem, _theta0, continuous_from_discrete
from workbench.identify.tffit import check_orders, fit_tf, scan_orders
from workbench.ingest import from_simulated
from workbench.catalog import DATASETS_DIR
from workbench.machine import load_machine
from workbench.machine.signals import frf_test_command, frf_test_run, simulate_run
from workbench.machine.simulator import Parts

SPEC = load_machine()
TS = SPEC.ts
NOMINAL_DYNAMICS = Parts(mode=False, lag=False, friction=False, cutting=False)  # sensors as specified


def eq16(axis):
    ax = SPEC.axes[axis]
    return np.array(ax.nominal_num), np.array(ax.nominal_den)


def response(num, den, f_hz):
    z = np.exp(2j * np.pi * np.asarray(f_hz) * TS)
    return np.polyval(num, z) / np.polyval(den, z)


def exact_frf(num, den, f_hz=np.linspace(0, 250, 1001), coherence=0.99):
    return Frf(2 * np.pi * f_hz, response(num, den, f_hz), response(num, den, f_hz), np.full(f_hz.size, coherence), TS)


def run_cli(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "workbench", *map(str, argv)], capture_output=True, text=True, cwd=cwd)


# -- FRF estimation ---------------------------------------------------------------------------------
def test_h1_of_a_known_system_from_noisy_data():
    from scipy.signal import lfilter

    rng = np.random.default_rng(3)
    num, den = eq16("x")
    u = rng.standard_normal(60_000)
    y = lfilter(np.concatenate(([0.0], num)), den, u) + 0.05 * rng.standard_normal(u.size)
    frf = estimate_frf(u, y, TS)
    band = frf.band(2, 200)
    g = response(num, den, frf.f_hz[band])
    err = np.abs(frf.h1[band] - g) / np.abs(g)
    assert np.median(err) < 0.02 and err.max() < 0.15
    assert np.all(frf.coherence[band] > 0.9)
    # H2 is the other bound: both unbiased here, H2 >= H1 in magnitude on average (output noise)
    assert np.mean(np.abs(frf.h2[band])) >= np.mean(np.abs(frf.h1[band]))
    assert frf.settings["segments"] == 59  # 120 s in 4 s segments, 50 % overlap


def test_frf_errors():
    with pytest.raises(IdentificationError, match="too short for Welch averaging"):
        estimate_frf(np.ones(1000), np.ones(1000), TS)
    with pytest.raises(IdentificationError, match="NaN"):
        estimate_frf(np.r_[np.ones(9999), np.nan], np.ones(10000), TS)
    with pytest.raises(IdentificationError, match="same length"):
        estimate_frf(np.ones(10000), np.ones(9999), TS)
    with pytest.raises(IdentificationError, match="window 'foo': not a scipy.signal window"):
        estimate_frf(np.ones(10000), np.ones(10000), TS, window="foo")
    with pytest.raises(IdentificationError, match="overlap = 1.5: expected 0 <= overlap < 1"):
        estimate_frf(np.ones(10000), np.ones(10000), TS, overlap=1.5)


# -- TF fit -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("axis", ["x", "y"])
def test_fit_recovers_eq16_from_its_exact_frf(axis):
    num, den = eq16(axis)
    fit = fit_tf(exact_frf(num, den), 3, 4)
    np.testing.assert_allclose(fit.num, num, atol=1e-9)
    np.testing.assert_allclose(fit.den, den, atol=1e-9)
    assert fit.rel_err_max < 1e-9 and fit.reflected == 0


@pytest.mark.parametrize("axis", ["x", "y"])
def test_a_held_static_gain_is_exact_and_costs_nothing_when_true(axis):
    """Eq. 16 has G(1) = 1: holding it there gives Eq. 16 back; from a band whose low end does not
    fix the gain (a 3 % error below 5 Hz), the free fit misses G(1) and the held one has it."""
    num, den = eq16(axis)
    g1 = np.sum(num) / np.sum(den)
    fit = fit_tf(exact_frf(num, den), 3, 4, static_gain=g1)
    np.testing.assert_allclose(fit.num, num, atol=1e-7)
    np.testing.assert_allclose(fit.den, den, atol=1e-7)
    assert fit.settings["static_gain"] == g1
    frf = exact_frf(num, den)
    f = frf.f_hz
    bent = Frf(frf.omega, frf.h1 * np.where(f < 5.0, 0.97, 1.0), frf.h2, frf.coherence, TS)
    free = fit_tf(bent, 3, 4, band_hz=(2.0, 200.0))
    held = fit_tf(bent, 3, 4, band_hz=(2.0, 200.0), static_gain=g1)
    assert abs(np.sum(held.num) / np.sum(held.den) - g1) < 1e-12
    assert abs(np.sum(free.num) / np.sum(free.den) - g1) > 1e-3
    assert held.rel_err_rms < 0.05  # the band is still fitted
    with pytest.raises(IdentificationError, match="static_gain"):
        fit_tf(frf, 3, 4, static_gain=0.0)


def test_fitted_response_equals_control_frequency_response():
    """Independent check: our polyval response and python-control's evaluate the same model."""
    import control

    num, den = eq16("y")
    rng = np.random.default_rng(0)
    frf = exact_frf(num, den)
    frf = Frf(frf.omega, frf.h1 * (1 + 0.01 * rng.standard_normal(frf.h1.size)), frf.h2, frf.coherence, TS)
    fit = fit_tf(frf, 3, 4)
    omega = 2 * np.pi * np.linspace(1, 249, 500)
    resp = control.frequency_response(fit.tf, omega)
    ours = fit.response(omega)
    theirs = resp.magnitude * np.exp(1j * resp.phase)
    np.testing.assert_allclose(ours, theirs, rtol=1e-12)
    assert fit.tf.dt == TS


def test_unstable_fit_is_reflected_and_said():
    # an FRF of a model with a pole outside the unit circle: no stable model matches it; the fit says
    # it reflected one pole and returns a stable model
    p = np.array([1.25, 0.5 + 0.3j, 0.5 - 0.3j])
    den = np.real(np.poly(p))
    num = np.array([0.2, 0.1, 0.05])
    frf = exact_frf(num, den)
    for stabilize in ("reflect", "constrain"):
        fit = fit_tf(frf, 2, 3, stabilize=stabilize)
        assert fit.reflected == 1
        assert np.all(np.abs(np.roots(fit.den)) < 1)
    fit = fit_tf(frf, 2, 3, stabilize="reflect")
    assert np.any(np.isclose(np.roots(fit.den), 1 / 1.25, atol=1e-6))


def test_order_scan_shows_where_order_stops_paying():
    num, den = eq16("x")
    scan = scan_orders(exact_frf(num, den), [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)])
    errs = {(nb, na): rms for nb, na, rms, _, _ in scan.rows}
    assert errs[(3, 4)] < 1e-8 and errs[(4, 5)] < 1e-6
    assert errs[(0, 1)] > errs[(1, 2)] > 1e-3 and errs[(2, 3)] > 1e-4
    assert "nb  na" in scan.table()


def test_orders_that_cannot_be_fitted():
    num, den = eq16("x")
    frf = exact_frf(num, den)
    with pytest.raises(IdentificationError, match="numerator order exceeds"):
        fit_tf(frf, 4, 3)
    with pytest.raises(IdentificationError, match="denominator order >= 1"):
        fit_tf(frf, 0, 0)
    with pytest.raises(IdentificationError, match="coefficients from 3 frequency points"):
        check_orders(3, 4, 3)
    with pytest.raises(IdentificationError, match="Nyquist"):
        fit_tf(frf, 3, 4, band_hz=(2, 300))
    with pytest.raises(IdentificationError, match="min_coherence = 2: expected 0 <= min_coherence < 1"):
        fit_tf(frf, 3, 4, min_coherence=2)


def test_low_coherence_is_refused():
    num, den = eq16("x")
    with pytest.raises(IdentificationError, match="coherence too low: 0 % of the 2-200 Hz band"):
        fit_tf(exact_frf(num, den, coherence=0.3), 3, 4)


# -- the sampled-data model -------------------------------------------------------------------------
def test_continuous_equivalent_round_trip():
    for axis in "xy":
        num, den = eq16(axis)
        cm = continuous_from_discrete(num, den, TS)
        n2, d2 = cm.zoh(TS)
        np.testing.assert_allclose(n2, num, atol=1e-12)
        np.testing.assert_allclose(d2, den, atol=1e-12)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_sampled_model_is_the_simulators_accelerometer(axis):
    """With the true poles and clock, the regressors reproduce the simulated accelerometer to round-off."""
    parts = Parts(**{**{n: False for n in Parts.names()}, "clock_error": True, "accel_bias": True})
    _, sim = frf_test_run(SPEC, axis, parts=parts, seed=1, duration_s=6.0)
    run = from_simulated(sim)
    acc = SPEC.accelerometer
    data = SampledData(TS, run.command_mm[axis], run.encoder_mm[axis], 1e-3, run.accel_t_dev_s, run.accel_m_s2[axis], 1 / acc.sample_rate_hz)
    cm = continuous_from_discrete(*eq16(axis), TS)
    blocks, th = _theta0(cm, acc.clock_offset_s, acc.clock_drift_ppm)
    prob = _Problem(data, blocks, use_encoder=True, skip_s=0.1)
    c, _, r_acc, _ = prob.solve(th)
    assert np.sqrt(np.mean(r_acc**2)) < 1e-8 * np.sqrt(np.mean(run.accel_m_s2[axis] ** 2))
    assert c[-1] == pytest.approx(acc.bias_m_s2, abs=1e-9)
    np.testing.assert_allclose(prob.model(th, c).residues, cm.residues, rtol=1e-7)
    # and the Jacobian (variable projection) against central differences, at the zero-residual point
    _, _, _, _, J = prob.solve(th, jac=True)
    for i in range(th.size):
        d = 1e-6 * max(1.0, abs(th[i]))
        hi, lo = th.copy(), th.copy()
        hi[i] += d
        lo[i] -= d
        jn = (prob.solve(hi)[1] - prob.solve(lo)[1]) / (2 * d)
        assert np.linalg.norm(J[:, i] - jn) <= 1e-4 * np.linalg.norm(jn)


# -- Must show: the reference machine, nominal dynamics, sensors as specified ------------------------
@pytest.fixture(scope="module")
def nominal_models():
    out = {}
    for axis in "xy":
        _, sim = frf_test_run(SPEC, axis, parts=NOMINAL_DYNAMICS, seed=0)
        run = from_simulated(sim)
        out[axis] = (run, identify_axis(run, axis))
    return out


@pytest.mark.parametrize("axis", ["x", "y"])
def test_nominal_machine_identified_as_eq16(nominal_models, axis):
    run, model = nominal_models[axis]
    f = np.linspace(2, 200, 2000)
    g16 = response(*eq16(axis), f)
    err = np.abs(model.response(2 * np.pi * f) - g16) / np.abs(g16)
    assert model.method == "sampled"
    assert err.max() <= 0.01, f"max relative error {err.max():.4f} against Eq. 16"
    # the clock comes out with it
    assert model.sampled.offset_s == pytest.approx(SPEC.accelerometer.clock_offset_s, abs=2e-6)
    assert model.sampled.drift_ppm == pytest.approx(SPEC.accelerometer.clock_drift_ppm, abs=0.05)
    # the accelerometer residual is its noise
    assert model.sampled.acc_rms_m_s2 == pytest.approx(SPEC.accelerometer.noise_rms_m_s2, rel=0.05)
    # independent check against python-control
    import control

    omega = 2 * np.pi * f
    resp = control.frequency_response(model.tf, omega)
    np.testing.assert_allclose(model.response(omega), resp.magnitude * np.exp(1j * resp.phase), rtol=1e-10)
    # the FRF fit alone is biased on a relative-degree-1 drive (why the refinement exists)
    err_frf = np.abs(model.frf_fit.response(omega) - g16) / np.abs(g16)
    assert err_frf.max() > 0.05


def test_nominal_x_resonant_pair(nominal_models):
    _, model = nominal_models["x"]
    true = continuous_from_discrete(*eq16("x"), TS)
    p_true = [p for p in true.poles if p.imag > 0][0]
    pairs = [r for r in model.poles if r.z.imag > 0]
    assert len(pairs) == 1
    wn_true, zeta_true = abs(p_true) / (2 * np.pi), -p_true.real / abs(p_true)
    assert pairs[0].f_hz == pytest.approx(wn_true, rel=0.01)
    assert pairs[0].zeta == pytest.approx(zeta_true, rel=0.05)


def test_encoder_prediction_of_eq16_is_quantization(nominal_models):
    run, model = nominal_models["x"]
    assert encoder_prediction_rms(run, "x", *eq16("x")) == pytest.approx(1e-3 / np.sqrt(12), rel=0.05)
    assert model.encoder_rms_mm["sampled"] < 1.1 * 1e-3 / np.sqrt(12) < model.encoder_rms_mm["frf"]


def test_model_file_round_trip(nominal_models, tmp_path):
    import control

    _, model = nominal_models["y"]
    path = save_model(model, tmp_path / "y.json", input_format="mcap")
    back = load_model(path)
    assert isinstance(back.tf, control.TransferFunction) and back.tf.dt == TS
    np.testing.assert_array_equal(back.num, model.num)
    np.testing.assert_array_equal(back.den, model.den)
    doc = json.loads(path.read_text())
    assert doc["orders"] == [3, 4] and doc["method"] == "sampled" and doc["provenance"]["git_commit"]
    assert set(doc["provenance"]["versions"]) >= {"numpy", "scipy", "control", "python"}
    assert len(doc["poles"]) == 4 and "continuous" in doc and len(doc["frf"]["f_hz"]) == model.frf.f_hz.size
    assert list(tmp_path.iterdir()) == [path]  # nothing else left behind


def test_bad_model_files(tmp_path):
    p = tmp_path / "m.json"
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(p)
    p.write_text("{not json")
    with pytest.raises(ModelFileError, match="not a JSON model file"):
        load_model(p)
    p.write_text(json.dumps({"format": "something"}))
    with pytest.raises(ModelFileError, match="not an axis-model file"):
        load_model(p)
    base = {"format": "feedrate-twin.axis-model", "version": 1, "axis": "x", "ts_s": 0.002, "num": [1.0], "den": [1.0, -0.5]}
    p.write_text(json.dumps({**base, "den": [1.0, "a"]}))
    with pytest.raises(ModelFileError, match="den: expected a non-empty list of finite numbers"):
        load_model(p)
    p.write_text(json.dumps({**base, "num": [1.0, 2.0, 3.0]}))
    with pytest.raises(ModelFileError, match="improper"):
        load_model(p)
    p.write_text(json.dumps({**base, "ts_s": -1}))
    with pytest.raises(ModelFileError, match="ts_s: expected > 0"):
        load_model(p)


# -- bad inputs of a whole identification -----------------------------------------------------------
@pytest.fixture(scope="module")
def short_x_run():
    _, sim = frf_test_run(SPEC, "x", seed=0, duration_s=12.0)
    return from_simulated(sim)


def test_no_excitation_on_the_axis(short_x_run):
    with pytest.raises(IdentificationError, match=r"no excitation on axis y: its commanded acceleration is 0 m/s² RMS; the test moves x"):
        identify_axis(short_x_run, "y")


def test_too_short_a_log():
    _, sim = frf_test_run(SPEC, "x", seed=0, duration_s=6.0)
    with pytest.raises(IdentificationError, match="the test lasts 6 s: too short for Welch averaging with 4 s segments"):
        identify_axis(from_simulated(sim), "x")


def test_accelerometer_not_on_the_axis(short_x_run):
    rng = np.random.default_rng(0)
    noise = {a: rng.standard_normal(v.size) for a, v in short_x_run.accel_m_s2.items()}
    run = short_x_run.with_accel(short_x_run.accel_t_dev_s, noise, {}, short_x_run.source)
    # refused with what is wrong: either the clock cannot be aligned on it (no motion seen; since
    # reference machine v2) or, aligned by chance, the coherence is too low
    from workbench.errors import WorkbenchError

    with pytest.raises(WorkbenchError, match="coherence too low|too little motion in 1-100 Hz to align the accelerometer clock"):
        identify_axis(run, "x", method="frf", clock_drift_ppm=20.0)


def test_no_accelerometer(short_x_run):
    from dataclasses import replace

    run = replace(short_x_run, accel_t_dev_s=None, accel_m_s2={})
    with pytest.raises(IdentificationError, match="no accelerometer channel accel_x"):
        identify_axis(run, "x")


# -- the CLI ----------------------------------------------------------------------------------------
def test_cli_identify_full_machine_writes_model_and_figure(tmp_path):
    out = tmp_path / "model.json"
    proc = run_cli("identify", DATASETS_DIR / "frf_x.mcap", "--out", out, "--scan")
    assert proc.returncode == 0, proc.stderr
    assert "axis x: G(z) orders 3,4" in proc.stdout and "order scan" in proc.stdout
    assert "against the machine file's nominal Eq. 16" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["axis"] == "x" and len(doc["order_scan"]) == 16
    assert doc["input"]["sha256"]["frf_x.mcap"]
    svg = (tmp_path / "model.svg").read_text()
    assert svg.startswith("<?xml") and "</svg>" in svg
    # again without --force: refused, nothing changed
    before = out.read_bytes()
    proc = run_cli("identify", DATASETS_DIR / "frf_x.mcap", "--out", out)
    assert proc.returncode == 2 and proc.stderr == f"error: {out}: exists; use --force to replace it\n"
    assert out.read_bytes() == before


def test_cli_identify_bad_inputs_one_line(tmp_path):
    proc = run_cli("identify", DATASETS_DIR / "frf_x.mcap", "--axis", "y", "--out", tmp_path / "m.json")
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1
    assert "no excitation on axis y" in proc.stderr
    proc = run_cli("identify", DATASETS_DIR / "frf_x.mcap", "--orders", "3", "--out", tmp_path / "m.json")
    assert proc.returncode == 2 and "--orders '3': expected two integers" in proc.stderr
    proc = run_cli("identify", DATASETS_DIR / "frf_x.mcap", "--orders", "5,4", "--out", tmp_path / "m.json")
    assert proc.returncode == 2 and "numerator order exceeds" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_cli_identify_both_axes_of_one_log(tmp_path):
    """A log with both axes excited at once (chirps of different lengths): --axis all writes both models."""
    from workbench.ingest import write_run

    tx = frf_test_command(SPEC, "x", duration_s=16.0)
    ty = frf_test_command(SPEC, "y", duration_s=16.0)
    sim = simulate_run(SPEC, {"x": tx.x_c, "y": ty.x_c[::-1].copy()}, parts=NOMINAL_DYNAMICS, seed=2)
    log = tmp_path / "both.mcap"
    write_run(from_simulated(sim, test="frf_xy"), log)
    proc = run_cli("identify", log, "--axis", "all", "--out", tmp_path / "m.json", "--plot", "png", "--method", "frf")
    assert proc.returncode == 0, proc.stderr
    for a in "xy":
        assert load_model(tmp_path / f"m_{a}.json").axis == a
        assert (tmp_path / f"m_{a}.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("axis", ["x", "y"])
def test_nominal_machine_identified_as_eq16_other_seeds(axis, seed):
    """The Must-show over more noise realizations (the default suite runs seed 0)."""
    _, sim = frf_test_run(SPEC, axis, parts=NOMINAL_DYNAMICS, seed=seed)
    model = identify_axis(from_simulated(sim), axis)
    f = np.linspace(2, 200, 2000)
    g16 = response(*eq16(axis), f)
    err = np.abs(model.response(2 * np.pi * f) - g16) / np.abs(g16)
    assert model.method == "sampled" and err.max() <= 0.01
    if axis == "x":
        true = [p for p in continuous_from_discrete(*eq16("x"), TS).poles if p.imag > 0][0]
        pair = [r for r in model.poles if r.z.imag > 0][0]
        assert pair.f_hz == pytest.approx(abs(true) / (2 * np.pi), rel=0.01)
        assert pair.zeta == pytest.approx(-true.real / abs(true), rel=0.05)


def test_gap_in_the_log_is_refused(short_x_run):
    from dataclasses import replace

    from workbench.errors import GapError

    keep = np.r_[0:3000, 3010 : short_x_run.t_s.size]  # 10 controller samples (20 ms) missing at 6 s
    sel = lambda d: {a: v[keep] for a, v in d.items()}  # noqa: E731
    run = replace(short_x_run, t_s=short_x_run.t_s[keep], command_mm=sel(short_x_run.command_mm), encoder_mm=sel(short_x_run.encoder_mm),
                  desired_mm=sel(short_x_run.desired_mm) if short_x_run.desired_mm else short_x_run.desired_mm,
                  spindle_rpm=short_x_run.spindle_rpm[keep] if short_x_run.spindle_rpm is not None else None)
    with pytest.raises(GapError, match=r"controller stream has a gap of 22 ms at t = 5.998000 s .*identification allows at most 0 ms"):
        identify_axis(run, "x")


from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


@st.composite
def stable_systems(draw):
    """A random stable system of orders (na - 1, na): poles inside radius 0.95, zeros off the unit circle."""

    def roots(n, radii):
        out = []
        while len(out) < n:
            r = draw(radii)
            if n - len(out) >= 2 and draw(st.booleans()):
                th = draw(st.floats(0.05, 3.0))
                out += [r * np.exp(1j * th), r * np.exp(-1j * th)]
            else:
                out.append(r * draw(st.sampled_from([1.0, -1.0])))
        return out

    na = draw(st.integers(1, 5))
    den = np.real(np.poly(roots(na, st.floats(0.05, 0.95))))
    zeros = roots(na - 1, st.one_of(st.floats(0.05, 0.9), st.floats(1.1, 3.0)))
    num = draw(st.floats(0.1, 2.0)) * np.real(np.poly(zeros)) if zeros else np.array([draw(st.floats(0.1, 2.0))])
    return num, den


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stable_systems())
def test_fit_recovers_random_stable_systems(system):
    """Known truth: the exact FRF of a random stable system is fitted back to its own response."""
    num, den = system
    na = den.size - 1
    frf = exact_frf(num, den)
    fit = fit_tf(frf, na - 1, na)
    band = frf.band(2, 200)
    g = frf.h1[band]
    err = np.abs(fit.response(frf.omega[band]) - g) / np.abs(g)
    assert err.max() < 1e-6, f"max relative error {err.max():.2e}"
    assert fit.reflected == 0 and np.all(np.abs(np.roots(fit.den)) < 1)


def test_nominal_with_the_drift_fixed():
    """``clock_drift_ppm`` known (e.g. from a long run): the offset alone is refined, the model as good."""
    _, sim = frf_test_run(SPEC, "x", parts=NOMINAL_DYNAMICS, seed=0)
    model = identify_axis(from_simulated(sim), "x", clock_drift_ppm=SPEC.accelerometer.clock_drift_ppm)
    f = np.linspace(2, 200, 2000)
    g16 = response(*eq16("x"), f)
    assert model.method == "sampled"
    assert np.max(np.abs(model.response(2 * np.pi * f) - g16) / np.abs(g16)) <= 0.01
    assert model.sampled.drift_ppm == SPEC.accelerometer.clock_drift_ppm
    assert model.sampled.offset_s == pytest.approx(SPEC.accelerometer.clock_offset_s, abs=2e-6)
