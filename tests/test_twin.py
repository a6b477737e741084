"""The digital twin: RLS against batch ridge, the affine window map, the internal model's poles,
the health guard, LPFBS against full-preview FBS, disturbance frequencies from data, §3.1."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import TwinError
from workbench.lti import Discrete
from workbench.twin.hybrid import HybridModel, window_map
from workbench.twin.internal_model import InternalModel

REPO = Path(__file__).resolve().parent.parent
TS = 0.002


def _data(n=600, seed=0):
    rng = np.random.default_rng(seed)
    xh = np.cumsum(rng.normal(size=n)) * 0.1
    x = xh + 0.05 * np.sin(np.arange(n) * 0.3) + 0.02 * np.sin(np.arange(n) * 1.05) + 0.01 * rng.normal(size=n)
    return xh, x


def _all_features(m: HybridModel, xh, x):
    """Ψ of every sample from rest, built independently of fit/partial_fit's bookkeeping."""
    n2, n3 = m.n2, m.n3
    e = x - xh
    rows = []
    et = InternalModel.design(m.internal_model_omegas, TS).filter(e)[0] if m.internal_model_omegas else None
    for k in range(xh.size):
        xl = [xh[max(k - j, 0)] for j in range(n2, -1, -1)]
        el = [e[k - j] if k - j >= 0 else 0.0 for j in range(n3, 0, -1)]
        row = [1.0, *xl, *el]
        if et is not None:
            row += [et[k - j] if k - j >= 0 else 0.0 for j in range(n3, 0, -1)]
        rows.append(row)
    return np.array(rows)


@pytest.mark.parametrize("omegas", [None, [523.6, 1047.2]], ids=["no-im", "im"])
@pytest.mark.parametrize("f0", [1.0, 0.99])
def test_rls_equals_exponentially_weighted_batch_ridge(omegas, f0):
    xh, x = _data()
    n0, lam = 100, 0.01
    m = HybridModel(2, 10, ridge_lambda=lam, forgetting=f0, internal_model_omegas=omegas, ts=TS).fit(xh[:n0], x[:n0])
    for j in range(n0, xh.size, 37):  # batch boundaries do not matter
        m.partial_fit(xh[j: j + 37], x[j: j + 37])
    Psi = _all_features(m, xh, x)
    n_rls = xh.size - n0
    # f0^n_rls (λ‖W‖² + Σ_batch0 r²) + Σ_k f0^(n_rls - 1 - k) r_k²
    w = np.concatenate([np.full(n0, f0**n_rls), f0 ** (n_rls - 1 - np.arange(n_rls))])
    W = np.linalg.solve(f0**n_rls * lam * np.eye(Psi.shape[1]) + Psi.T @ (w[:, None] * Psi), Psi.T @ (w * x))
    assert np.max(np.abs(m.W_ - W)) / np.max(np.abs(W)) < 1e-8
    assert m.n_updates_ == n_rls and not m.resets_


@pytest.mark.parametrize("f0", [1.0, 0.98])
@pytest.mark.parametrize("batch", [1, 30, 64, 200])
def test_block_rls_equals_the_sample_by_sample_recursion(f0, batch):
    """The exact block update (Woodbury) against Eq. 5 sample by sample: weights, covariance and
    every a-priori error to 1e-9 (relative), unmeasured samples skipped alike, across block and
    batch boundaries."""
    rng = np.random.default_rng(7)
    d, n = 24, 400
    R = rng.normal(size=(n, d)) * np.geomspace(1, 1e-2, d)  # feature scales as unequal as the twin's
    y = R @ rng.normal(size=d) + 0.01 * rng.normal(size=n)
    good = rng.random(n) > 0.05
    W0, P0 = rng.normal(size=d) * 0.1, np.eye(d) * 100.0
    ws, ps, es = HybridModel._rls_sequential(R, y, good, W0.copy(), P0.copy(), f0, np.empty(int(good.sum())))
    wb, pb, eb, i = W0.copy(), P0.copy(), np.empty(int(good.sum())), 0
    for j in range(0, n, batch):
        k = int(good[j: j + batch].sum())
        wb, pb, e = HybridModel._rls(R[j: j + batch], y[j: j + batch], good[j: j + batch], wb, pb, f0, np.empty(k))
        eb[i: i + k] = e
        i += k
    assert np.max(np.abs(wb - ws)) <= 1e-9 * np.max(np.abs(ws))
    assert np.max(np.abs(pb - ps)) <= 1e-9 * np.max(np.abs(ps))
    assert np.max(np.abs(eb - es)) <= 1e-9 * np.max(np.abs(es))


def test_rls_with_forgetting_one_equals_ridge_on_all_samples():
    xh, x = _data(seed=1)
    a = HybridModel(2, 20, ridge_lambda=0.01, internal_model_omegas=[523.6], ts=TS).fit(xh[:30], x[:30])
    for j in range(30, xh.size, 30):
        a.partial_fit(xh[j: j + 30], x[j: j + 30])
    b = HybridModel(2, 20, ridge_lambda=0.01, internal_model_omegas=[523.6], ts=TS).fit(xh, x)
    assert np.max(np.abs(a.W_ - b.W_)) / np.max(np.abs(b.W_)) < 1e-8
    assert np.max(np.abs(a.P_ - b.P_)) / np.max(np.abs(b.P_)) < 1e-8


def _predict_by_recursion(m: HybridModel, x_hat) -> np.ndarray:
    """Eqs. 2 and 6 sample by sample (the reference ``predict``'s filter form is held to): each
    sample's features from the lags, its error appended, ẽ stepped through the internal model."""
    x_hat = np.asarray(x_hat, dtype=float) * m._k
    n, n2, n3 = x_hat.size, m.n2, m.n3
    w0, wx, we, wt = m._weight_blocks()
    X = np.concatenate([m.xhat_hist_, x_hat])
    E = np.concatenate([m.e_hist_, np.zeros(n)])
    ET = np.concatenate([m.et_hist_, np.zeros(n)])
    if m.im_ is not None:
        A, B, C, D = m.im_.state_space()
        s = m.zi_.copy()
    out = np.empty(n)
    for k in range(n):
        z = w0 + wx @ X[k: k + n2 + 1] + we @ E[k: k + n3] + (wt @ ET[k: k + n3] if m.im_ is not None else 0.0)
        out[k] = z
        E[n3 + k] = e = z - x_hat[k]
        if m.im_ is not None:
            ET[n3 + k] = C @ s + D * e
            s = A @ s + B * e
    return out / m._k


@pytest.mark.parametrize("lags", [(2, 20), (0, 1), (7, 45)], ids=["2-20", "0-1", "7-45"])
@pytest.mark.parametrize("omegas", [None, [523.6], [100.0, 733.0, 1500.0]], ids=["no-im", "im", "im3"])
def test_predict_as_one_filter_equals_the_recursion(omegas, lags):
    xh, x = _data(seed=3)
    m = HybridModel(*lags, internal_model_omegas=omegas, ts=TS).fit(xh[:200], x[:200])
    for j in range(200, 440, 30):
        m.partial_fit(xh[j: j + 30], x[j: j + 30])
    for n in (1, 30, 150):
        xb = xh[440: 440 + n] + 0.3
        ref = _predict_by_recursion(m, xb)
        assert np.max(np.abs(m.predict(xb) - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref)))
        A, c = m.affine_map(n)
        assert np.max(np.abs(A @ xb + c - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref)))


@pytest.mark.parametrize("omegas", [None, [523.6]], ids=["no-im", "im"])
def test_affine_window_map_equals_predict(omegas):
    xh, x = _data(seed=2)
    m = HybridModel(2, 30, internal_model_omegas=omegas, ts=TS).fit(xh[:300], x[:300]).partial_fit(xh[300:450], x[300:450])
    rng = np.random.default_rng(5)
    A, c = m.affine_map(30)
    for _ in range(5):
        xb = rng.normal(size=30) * 20
        p = m.predict(xb)
        assert np.max(np.abs(A @ xb + c - p)) <= 1e-9 * max(1.0, np.max(np.abs(p)))
    # through a physics map x̂ = Π x_d + b (Eq. 9)
    Pi, b = rng.normal(size=(30, 50)) * 0.1 + np.eye(30, 50), rng.normal(size=30)  # 30 committed rows over a 50-sample horizon
    T, T0 = window_map(m, Pi, b)
    xd = rng.normal(size=50) * 10
    assert np.max(np.abs(T @ xd + T0 - m.predict(Pi @ xd + b))) <= 1e-9 * max(1.0, np.max(np.abs(T @ xd + T0)))


@pytest.mark.parametrize("omegas", [[523.6], [100.0, 733.0, 1500.0], [0.95 * np.pi / TS]])
def test_internal_model_poles_at_the_frequencies(omegas):
    im = InternalModel.design(omegas, TS)
    p = im.poles()
    assert np.allclose(np.abs(p), 1.0, rtol=0, atol=1e-12)
    got = np.sort(np.abs(np.angle(p))) / TS
    want = np.sort(np.repeat(omegas, 2))
    assert np.max(np.abs(got - want) / want) < 1e-6
    # the gain is infinite at ωi and ~1 (one unit per term) near DC, like L(s)
    assert abs(im.response(np.array([1e-3]))[0] - len(omegas)) < 1e-6
    assert abs(im.response(np.array([omegas[0] * (1 + 1e-6)]))[0]) > 1e4
    # batch filtering and the predictor's state space agree
    e = np.random.default_rng(0).normal(size=200)
    y, zf = im.filter(e[:120])
    y2, _ = im.filter(e[120:], zf)
    A, B, C, D = im.state_space()
    s = np.zeros(im.order)
    ys = []
    for v in e:
        ys.append(C @ s + D * v)
        s = A @ s + B * v
    assert np.allclose(np.concatenate([y, y2]), ys, atol=1e-10)


def test_internal_model_frequency_outside_the_band_is_refused():
    with pytest.raises(TwinError, match=r"omega 1600 rad/s is outside \(0, pi/Ts\) = \(0, 1570.8\) rad/s"):
        InternalModel.design([1600.0], TS)


def test_predict_refuses_an_unfitted_model_and_bad_input():
    with pytest.raises(TwinError, match="not fitted yet"):
        HybridModel().predict(np.zeros(5))
    xh, x = _data()
    m = HybridModel(2, 5).fit(xh[:100], x[:100])
    with pytest.raises(TwinError, match="non-finite"):
        m.predict(np.array([0.0, np.nan]))
    with pytest.raises(TwinError, match="forgetting"):
        HybridModel(forgetting=1.5).fit(xh[:100], x[:100])


def test_health_guard_resets_on_wind_up_and_on_nan_and_never_predicts_nan():
    xh, x = _data(seed=3)
    m = HybridModel(2, 5, forgetting=0.7, max_trace=1e6).fit(xh[:100], x[:100])
    const = np.full(60, xh[99])  # no excitation: P grows as f0^-n
    for _ in range(4):
        m.partial_fit(const, const)
    wind = [h for h in m.resets_ if h.reset and "wind-up" in h.reset]
    assert wind and wind[0].trace_p == pytest.approx(np.trace(m.P_init_))
    assert all(h.trace_p <= 1e6 for h in m.health_)
    # NaN measurements: not learned from, recorded, state finite, predictions finite
    n_before = m.n_updates_
    bad = x[100:160].copy()
    bad[[3, 10, 11]] = np.nan
    m.partial_fit(xh[100:160], bad)
    assert m.n_updates_ == n_before + 57
    assert "3 non-finite measurements not learned from (first at sample 3)" in m.resets_[-1].reset
    assert np.isfinite(m.W_).all() and np.isfinite(m.P_).all()
    assert np.isfinite(m.predict(xh[160:190])).all()
    # a batch that makes the state non-finite: the state before it is kept, P reset
    huge = np.full(30, 1e300)
    m.partial_fit(huge, -huge)
    assert "non-finite weights or covariance" in m.resets_[-1].reset
    assert np.isfinite(m.predict(xh[190:220])).all()


def test_health_records_every_update():
    xh, x = _data()
    m = HybridModel(2, 10).fit(xh[:100], x[:100])
    for j in range(100, 400, 50):
        m.partial_fit(xh[j: j + 50], x[j: j + 50])
    assert len(m.health_) == 7 and all(np.isfinite(h.cond_p) and h.innovation_rms_mm > 0 for h in m.health_[1:])


# ---------------------------------------------------------------------------------------------- LPFBS
@pytest.fixture(scope="module")
def butterfly_x():
    from workbench.ingest import read_run
    from workbench.machine import load_machine

    spec = load_machine()
    run = read_run(REPO / "datasets" / "butterfly_air.mcap")
    return run.command_mm["x"], spec.axes["x"].nominal_num, spec.axes["x"].nominal_den


def test_lpfbs_matches_full_preview_fbs_on_the_butterfly(butterfly_x):
    from scipy.signal import lfilter

    from workbench.twin.lpfbs import fbs_full, lpfbs_run

    xd, num, den = butterfly_x
    xc_f, xh_f = fbs_full(xd, num, den)
    xc_l, xh_l = lpfbs_run(xd, Discrete(num, den, TS))
    assert np.max(np.abs(xh_l - xh_f)) < 1e-4  # mm: 0.018 µm measured
    assert np.sqrt(np.mean((xd - xh_l) ** 2)) < 1e-3  # tracking 0.14 µm RMS (37 µm without pre-compensation)
    # x̂ is Ĝ of the command (the truncated impulse response costs < 0.01 µm)
    b = np.concatenate([np.zeros(len(den) - len(num)), num])
    exact = lfilter(b, den, xc_l - xc_l[0]) + xc_l[0] * np.polyval(num, 1) / np.polyval(den, 1)
    assert np.max(np.abs(exact - xh_l)) < 1e-4


def test_lpfbs_window_map_equals_the_committed_window(butterfly_x):
    from workbench.twin.lpfbs import Lpfbs

    xd, num, den = butterfly_x
    L = Lpfbs(Discrete(num, den, TS), window=30).start(xd[0])
    pad = np.concatenate([xd, np.full(1000, xd[-1])])
    for _ in range(40):
        L.step(pad[L.k: L.k + L.preview])
    wm = L.window_map()
    rng = np.random.default_rng(0)
    xd_h = pad[L.k: L.k + L.preview] + rng.normal(0, 0.01, L.preview)
    want = wm.Pi @ xd_h + wm.b
    _, x_hat = L.step(xd_h)
    assert np.max(np.abs(want[: L.window] - x_hat)) < 1e-9


# ---------------------------------------------------------------------------------------------- from data
def test_suggested_internal_model_is_the_spindle_harmonics_on_machining_and_nothing_in_air():
    from workbench.ingest import read_run
    from workbench.machine import load_machine
    from workbench.twin.evaluate import suggest_internal_model

    spec = load_machine()
    f_sp = spec.cutting.spindle_rpm / 60
    for axis in ("x", "y"):
        num, den = spec.axes[axis].nominal_num, spec.axes[axis].nominal_den
        mach = suggest_internal_model(read_run(REPO / "datasets" / "butterfly_machining.mcap"), axis, Discrete(num, den, TS))
        assert sorted(s.harmonic for s in mach) == [1, 2]
        for s in mach:
            assert abs(s.f_hz - s.harmonic * f_sp) < 0.05 and s.strength_db > 30
        assert suggest_internal_model(read_run(REPO / "datasets" / "butterfly_air.mcap"), axis, Discrete(num, den, TS)) == []


def test_twin_on_the_machining_log_beats_physics_only():
    from workbench.ingest import read_run
    from workbench.machine import load_machine
    from workbench.twin.evaluate import evaluate_twin

    spec = load_machine()
    run = read_run(REPO / "datasets" / "butterfly_machining.mcap")
    ev = evaluate_twin(run, "x", spec.nominal("x"))
    assert ev.rms_hybrid_mm < 0.3 * ev.rms_physics_mm  # measured: 9.1 µm against 65.8 µm
    assert ev.rms_hybrid_im_mm <= ev.rms_hybrid_mm  # the internal model at 116.7 and 233.3 Hz helps a little (1 %)
    # the spindle's harmonics, labelled; on reference machine v2 also x's 12 Hz structural mode,
    # which rings through the error at its own frequency (a peak of the spectrum, no harmonic)
    labelled = sorted((round(s.f_hz, 1), s.harmonic) for s in ev.suggested if s.harmonic is not None)
    assert labelled == [(116.7, 1), (233.3, 2)]
    others = [s.f_hz for s in ev.suggested if s.harmonic is None]
    assert all(abs(f - spec.axes["x"].mode_pole_hz) < 0.5 for f in others)


def test_sec31_pipeline_runs_and_reports_ours_beside_the_paper(tmp_path):
    from workbench.pipeline import load_pipeline, run_pipeline

    plan = load_pipeline(REPO / "pipelines" / "sec31.toml", overrides=[])
    result = run_pipeline(plan, tmp_path / "r", cache_dir=tmp_path / "c")
    doc = json.loads((result.out_dir / "metrics.json").read_text())
    m = doc["metrics"]["section"]
    from workbench import seed

    assert m["paper_reduction_pct"] == seed.SEC31_IM_REDUCTION_PCT and len(m["variants"]) == 15 and set(m["scan"]["reduction_pct"]) == {"mm", "m"}
    base = m["base"]
    assert base["rms_without_im_mm"] < 0.2 * base["rms_physics_mm"] and base["guard_resets"] == 0
    assert "27.7 %" in (result.out_dir / "index.html").read_text()


def test_twin_steps_refuse_ambiguous_physics_models_and_spindle_harmonics_without_a_spindle():
    from workbench.identify.steps import nominal_model
    from workbench.ingest.steps import run_log
    from workbench.pipeline.registry import call_step
    from workbench.twin.steps import precompensation_check

    air = run_log(REPO / "datasets" / "butterfly_air.mcap", salvage=False)
    g = nominal_model(REPO / "datasets" / "machines" / "reference_machine.toml", axis="x")
    with pytest.raises(TwinError, match="give exactly one physics model"):
        call_step("twin_evaluation", air, None, None, axis="x")
    with pytest.raises(TwinError, match="the log has no spindle speed"):
        call_step("twin_evaluation", air, None, g, axis="x", spindle_harmonics=(1, 2))
    with pytest.raises(TwinError, match="no axis 'z'"):
        precompensation_check(air, None, g, axis="z", degree=5, knot_spacing=8, window=30, preview=None, n_trunc=None)


@pytest.mark.slow
def test_twin_pipeline_on_the_butterfly_runs(tmp_path):
    from workbench.pipeline import load_pipeline, run_pipeline

    result = run_pipeline(load_pipeline(REPO / "pipelines" / "twin.toml"), tmp_path / "r", cache_dir=tmp_path / "c")
    m = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]
    for key in ("x_air", "y_air", "x_machining", "y_machining", "x_machining_nominal", "y_machining_nominal"):
        assert m["section"][key]["rms_hybrid_mm"] < 0.3 * m["section"][key]["rms_physics_mm"]
    assert m["section"]["x_air"]["internal_model_hz"] == [] and len(m["section"]["x_machining"]["internal_model_hz"]) == 2
    assert m["precompensation"]["x_nominal"]["xhat_diff_max"] < 1e-4


def test_lpfbs_without_explicit_matrices_equals_the_explicit_ones(monkeypatch):
    """A long preview (a lightly damped model) switches LPFBS to slice sums and a Cholesky factor;
    on the same model both give the same commands, predictions and window maps (to 1e-9)."""
    from scipy import signal

    import workbench.twin.lpfbs as lp

    wn, zeta = 2 * np.pi * 12.0, 0.02  # a 12 Hz mode at ζ 0.02: a preview of about 2000 samples
    num, den = signal.cont2discrete(([wn**2], [1, 2 * zeta * wn, wn**2]), TS, method="zoh")[:2]
    num = np.ravel(num)
    t = np.arange(600) * TS
    x_d = 5.0 * (1 - np.cos(2 * np.pi * 1.5 * t))
    out = {}
    for name, long in (("explicit", 10**12), ("factored", 0)):
        monkeypatch.setattr(lp, "LONG", long)
        L = lp.Lpfbs(Discrete(num, den, TS), window=30).start(x_d[0])
        xc, xh, maps = [], [], []
        for j in range(0, 300, 30):
            wm = L.window_map(90)
            maps.append((wm.Pi, wm.b))
            h = np.concatenate([x_d[j:], np.full(max(0, j + L.preview - x_d.size), x_d[-1])])[: L.preview]
            c, p = L.step(h)
            xc.append(c)
            xh.append(p)
        out[name] = (np.concatenate(xc), np.concatenate(xh), maps)
    assert L.preview > 1000
    a, b = out["explicit"], out["factored"]
    for u, v in ((a[0], b[0]), (a[1], b[1])):
        assert np.max(np.abs(u - v)) <= 1e-9 * np.max(np.abs(u))
    for (pa, ba), (pb, bb) in zip(a[2], b[2]):
        assert np.max(np.abs(pa - pb)) <= 1e-9 * np.max(np.abs(pa)) and np.max(np.abs(ba - bb)) <= 1e-9 * max(1.0, np.max(np.abs(ba)))


def test_lpfbs_kept_history_matrices_give_the_same_runs(monkeypatch, butterfly_x):
    """LPFBS keeps the committed history's basis matrix per knot phase (Lpfbs.HISTORY_CACHED): the
    commands, predictions and window maps are those built afresh each window, to the bit."""
    import workbench.twin.lpfbs as lp

    xd, num, den = butterfly_x
    x_d = xd[:3000]
    out = {}
    for name, cached in (("kept", 100_000), ("afresh", 0)):
        monkeypatch.setattr(lp.Lpfbs, "HISTORY_CACHED", cached)
        L = lp.Lpfbs(Discrete(num, den, TS), window=30).start(x_d[0])
        runs = []
        for j in range(0, x_d.size - L.preview, 30):
            wm = L.window_map(120)
            runs += [wm.Pi, wm.b, *L.step(x_d[j: j + L.preview])]
        out[name] = runs
    assert len(out["kept"]) > 300 and all(np.array_equal(a, b) for a, b in zip(out["kept"], out["afresh"]))


def test_lpfbs_committed_count_in_closed_form():
    """Lpfbs.step commits the coefficients whose support starts before the window's end, counted
    in closed form from the knot phase: the count of the starts themselves, over phases."""
    for spacing in (1, 3, 5, 8):
        for window in (1, 7, 30):
            for s0 in range(-60, 60):
                for n in range(12):
                    want = int(np.sum(s0 + spacing * np.arange(n) < window))
                    assert min(max(-((s0 - window) // spacing), 0), n) == want


def test_rls_vector_solve_is_scipys_to_the_bit():
    """The block update's vector triangular solve calls LAPACK as scipy's solve_triangular does for
    a C-ordered Cholesky factor: the same bits (if scipy's path changes, the weights' last bits may)."""
    from scipy.linalg import solve_triangular
    from scipy.linalg.lapack import dtrtrs

    rng = np.random.default_rng(1)
    for n in (1, 2, 30, 64):
        A = rng.normal(size=(n, n))
        G = np.linalg.cholesky(A @ A.T + n * np.eye(n))
        v = rng.normal(size=n)
        assert np.array_equal(dtrtrs(G.T, v, lower=0, trans=1)[0], solve_triangular(G, v, lower=True, check_finite=False))


def test_lower_toeplitz_is_scipys():
    from scipy.linalg import toeplitz

    from workbench.twin.hybrid import _lower_toeplitz

    for n in (1, 2, 7, 120):
        h = np.random.default_rng(n).normal(size=n)
        assert np.array_equal(_lower_toeplitz(h), toeplitz(h, np.zeros(n)))


def test_servo_maps_extension_equals_the_explicit_product():
    """The closed loop's servo maps: the horizon's extension over the rest of LPFBS's preview (its
    last value held) is summed into the horizon's last column, kept per knot phase; the same as
    the explicit product ``Π E`` to 1e-12, window after window."""
    import workbench.feedrate.servo as sv

    spec_axes = {a: Discrete([0.0, 0.05, 0.04], [1.0, -1.6, 0.69], TS) for a in "xy"}
    s = sv.ServoPredictor(spec_axes, ts=TS, x0_mm=np.zeros(2), n_w=30, n_h=60, n_rest=30, n_ahead=30)
    n_k, n = 90, 120
    for j in range(12):  # a few knot phases, each more than once
        for a in "xy":
            pre = s.pre[a]
            Pi = pre.window_map(n).Pi
            E = np.vstack([np.eye(n_k), np.tile(np.eye(n_k)[-1], (pre.preview - n_k, 1))])
            M = s._extended(a, Pi)
            assert np.max(np.abs(M - Pi @ E)) <= 1e-12 * max(1.0, np.max(np.abs(Pi)))
        s.commands(np.column_stack([np.full(s.pre["x"].preview, 0.01 * j)] * 2))
    assert len(s._M) < 2 * 12  # kept per phase, not per window


def test_the_loop_predicts_the_window_it_ran_with_the_map_it_planned_with():
    """ServoPredictor.learn: the twin's x̃ of the window just run comes from the affine map that
    maps() computed for it (the same weights: no update in between), equal to predict() to 1e-12."""
    import workbench.feedrate.servo as sv

    rng = np.random.default_rng(4)
    models = {a: Discrete([0.0, 0.05, 0.04], [1.0, -1.6, 0.69], TS) for a in "xy"}
    xh = np.cumsum(rng.normal(size=600)) * 0.01
    twins = {a: HybridModel(2, 30).fit(xh, xh + 0.01 * np.sin(np.arange(600) * 0.2)) for a in "xy"}
    s = sv.ServoPredictor(models, ts=TS, x0_mm=np.zeros(2), n_w=30, n_h=60, n_rest=30, n_ahead=30, twins=twins)
    for j in range(4):
        s.maps(np.column_stack([np.linspace(0, 1, 30) + j] * 2))
        xc, xp = s.commands(np.column_stack([np.linspace(j, j + 1, s.pre["x"].preview)] * 2))
        expect = np.column_stack([twins[a].predict(xp[:, i]) for i, a in enumerate("xy")])
        assert set(s._next) == {"x", "y"}  # the maps' own, used below
        got = s.learn(xp, xp + 0.001 * rng.normal(size=xp.shape))
        assert not s._next
        np.testing.assert_allclose(got, expect, rtol=0, atol=1e-12 * max(1.0, np.abs(expect).max()))


def test_the_covariance_condition_estimate_and_the_guard_that_reads_it():
    """cond(P) is LAPACK's 1-norm estimate: within the dimension of the exact 2-norm condition
    number either way (measured 3.7-6.1x above it at 64), inf for a matrix that is not positive
    definite or not finite; a P past max_cond is reset by the guard, and the reset says why."""
    from workbench.twin.hybrid import _cond_sym

    rng = np.random.default_rng(7)
    for d in (8, 64):
        A = rng.normal(size=(d, d))
        P = A @ A.T + 1e-6 * np.eye(d)
        c2 = np.linalg.cond(P)
        assert c2 / d <= _cond_sym(P) <= d * c2
    assert _cond_sym(-np.eye(4)) == float("inf") and _cond_sym(np.full((3, 3), np.nan)) == float("inf")
    xh = np.cumsum(rng.normal(size=400)) * 0.01
    m = HybridModel(2, 5, max_cond=1e3).fit(xh[:200], xh[:200] + 0.001 * rng.normal(size=200))
    m.partial_fit(xh[200:230], xh[200:230])
    assert m.resets_ and "covariance" in m.resets_[-1].reset
    np.testing.assert_array_equal(m.P_, m.P_init_)


def test_spindle_harmonics_above_nyquist_are_folded_to_their_alias_and_labelled():
    """Issue 19: 9000 rpm, 3 flutes at 500 Hz: the tooth passing (450 Hz) shows at 50 Hz; a harmonic
    on 0 or on the Nyquist frequency is dropped with a one-line warning, not an error."""
    from workbench.twin.internal_model import InternalModel, fold_hz, spindle_harmonics

    h, notes = spindle_harmonics(9000, [1, 3], 0.002)
    assert [round(x.hz, 9) for x in h] == [150.0, 50.0] and notes == []
    assert "above the Nyquist frequency: its alias" in h[1].source and "alias" not in h[0].source
    InternalModel.design([x.omega for x in h], 0.002)  # both inside (0, pi/Ts)
    h, notes = spindle_harmonics(7500, [1, 2, 4], 0.002)  # 125 Hz; 250 Hz = Nyquist; 500 Hz -> 0
    assert [x.hz for x in h] == [125.0] and len(notes) == 2 and all("\n" not in n and "dropped" in n for n in notes)
    h, notes = spindle_harmonics(6000, [1, 4], 0.002)  # 100 Hz, and 400 Hz -> 100 Hz again
    assert len(h) == 1 and "where 1x spindle (100 Hz) is already" in notes[0]
    assert fold_hz(450.0, 0.002) == pytest.approx(50.0) and fold_hz(520.0, 0.002) == pytest.approx(20.0) and fold_hz(116.7, 0.002) == 116.7
    # the same sinusoid at the sample instants: a 450 Hz tone sampled at 500 Hz is a 50 Hz one
    t = np.arange(100) * 0.002
    assert np.allclose(np.cos(2 * np.pi * 450 * t), np.cos(2 * np.pi * 50 * t))


def test_a_harmonic_above_nyquist_is_found_in_the_data_at_its_alias_and_labelled():
    """The suggestion from a run's prediction error names the harmonic a 50 Hz peak is the alias of."""
    from workbench.ingest import from_simulated
    from workbench.machine import load_machine, simulate_run
    from workbench.twin.evaluate import suggest_internal_model

    spec = load_machine(REPO / "datasets" / "machines" / "compliant_gantry.toml")  # 9000 rpm, harmonics 1 and 3
    t = np.arange(15000) * spec.ts
    x = 20.0 * np.sin(2 * np.pi * 0.2 * t)  # a slow back and forth: a path speed for the cutting to scale with
    sim = simulate_run(spec, {"x": x, "y": 0.5 * x}, scenario="machining", seed=3)
    run = from_simulated(sim)
    ax = spec.axes["x"]
    found = suggest_internal_model(run, "x", Discrete(ax.nominal_num, ax.nominal_den, run.ts))
    by_h = {s.harmonic: s for s in found if s.harmonic}
    assert 1 in by_h and not by_h[1].alias and abs(by_h[1].f_hz - 150.0) < 0.5
    assert 3 in by_h and by_h[3].alias and abs(by_h[3].f_hz - 50.0) < 0.5


def test_sec31_in_the_seeds_si_units_comes_within_ten_points_of_the_seed():
    """Issue 19: the twin's regression in metres (the seed's dSPACE, SI), the seed's settings
    otherwise (λ 0.01): the internal model's reduction within ±10 points of the seed's 27.7 %; in
    mm it is about 0 (the ridge and the bias weigh the features differently: the unit is a setting)."""
    from workbench.twin.sec31 import run_sec31

    si = run_sec31(feature_unit="m")
    mm = run_sec31()
    assert abs(si.reduction_pct - 27.7) <= 10.0 and abs(mm.reduction_pct) < 5.0
    assert si.params["feature_unit"] == "m" and mm.rms_with_im_mm < si.rms_with_im_mm  # mm predicts better in absolute terms


def test_feature_unit_reaches_the_twin_of_every_step():
    from workbench.pipeline.registry import registry

    reg = registry()
    for name in ("sec31_run", "twin_evaluation", "feedrate_comparison"):
        p = reg[name].params["feature_unit"]
        assert p.default == "mm" and set(p.choices) == {"mm", "m"}, name


def test_sec31_scan_over_lambda_and_unit_shows_the_ridge_acting_on_the_feature_scale():
    """Issue 19: the internal model's cut against λ in both units. Features in m are 1000 times smaller
    than in mm, so their weights are 1000 times larger and the same λ weighs 10⁶ times more: the largest
    cut in m sits 10⁶ lower in λ than in mm (the bias column aside); each grid point is the study itself."""
    from workbench.pipeline.registry import call_step
    from workbench.twin.sec31 import run_sec31, scan_sec31

    base = run_sec31().params
    lams = (1e-4, 1e-2, 1.0, 1e2, 1e4, 1e6)
    scan = scan_sec31(base, ridge_lambdas=lams, feature_units=("mm", "m"))
    red = scan.reduction_pct
    assert red.shape == (2, len(lams))
    best_mm, best_m = lams[int(red[0].argmax())], lams[int(red[1].argmax())]
    assert best_mm / best_m == pytest.approx(1e6)
    assert red[0].max() > 20 and red[1].max() > 20  # in either unit the ridge can make the internal model matter
    one = run_sec31(ridge_lambda=1e2, feature_unit="m")
    assert scan.rms_with_im_mm[1, 3] == one.rms_with_im_mm and scan.reduction_pct[1, 3] == pytest.approx(one.reduction_pct)
    section = call_step("sec31_section", run_sec31(), (), scan, title="§3.1")
    assert section.metrics["scan"]["reduction_pct"]["m"][1] == pytest.approx(red[1, 1])
    with pytest.raises(Exception, match="at least one ridge"):
        scan_sec31(base, ridge_lambdas=(), feature_units=("mm",))


def test_hybrid_model_params_follow_scikit_learn_and_its_settings_travel_whole():
    """get_params / set_params as scikit-learn's; from_settings takes the twin's settings whole; a
    clone is unfitted and its own; an unknown parameter is refused."""
    from dataclasses import replace

    from workbench.twin.settings import TWIN

    twin = replace(TWIN, n2=3, n3=12, forgetting=0.99, feature_unit="m")
    m = HybridModel.from_settings(twin, omegas=[10.0], ts=1e-3)
    p = m.get_params()
    assert list(p) == ["n2", "n3", "ridge_lambda", "forgetting", "internal_model_omegas", "ts", "max_trace", "max_cond", "feature_unit", "feed_harmonics", "friction_feature"]
    assert (p["n2"], p["n3"], p["forgetting"], p["feature_unit"], p["internal_model_omegas"], p["ridge_lambda"]) == (3, 12, 0.99, "m", [10.0], TWIN.ridge_lambda)
    assert HybridModel(**p).get_params() == p  # the constructor takes what get_params gives
    assert m.set_params(n2=4) is m and m.n2 == 4
    c = m.clone(n3=5)
    assert c is not m and (c.n2, c.n3, m.n3) == (4, 5, 12)
    x = np.sin(np.arange(400) * 0.05)
    m.fit(x, x + 0.01)
    assert set(m.__dict__) > set(HybridModel._PARAMS) and set(m.clone().__dict__) == set(HybridModel._PARAMS)  # fitted state stays behind
    with pytest.raises(TwinError, match=r"unknown parameters \['lambda'\]"):
        m.set_params(**{"lambda": 1.0})


def _cutting_like(n=6000, seed=11):
    """A feed that varies, the physics prediction its integral, and the measurement with a
    feed-proportional harmonic error as the machine file writes it: (F / 30) Σ a_k sin(ω_k t + φ_k)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    feed = 18.0 + 12.0 * np.sin(2 * np.pi * 0.4 * t) * np.sign(np.sin(2 * np.pi * 0.13 * t))
    omegas = [2 * np.pi * 116.7, 2 * np.pi * 233.3]
    amp, phase = [0.02, 0.03], [0.4, 2.1]
    xh = np.cumsum(feed) * TS
    harm = feed / 30.0 * sum(a * np.sin(w * t + ph) for a, w, ph in zip(amp, omegas, phase))
    return t, feed, xh, xh + harm + 5e-4 * rng.normal(size=n), omegas, amp, phase


def test_feed_harmonics_learn_the_amplitudes_at_30_mm_s_and_their_maps_equal_predict():
    """With feed harmonics the twin's weights of (F/30) sin, cos ω_k t are the harmonics' amplitudes
    at 30 mm/s (known answer: 20 and 30 µm, within 5 %: the internal model's ẽ lags at the same
    frequencies take a share of them, measured 3.4 %); predict equals A x̂ + B F + c (affine_map,
    feed_map) to 1e-9; the 90-sample predictions beat the seed's twin (the internal model alone) by
    over 3x on this feed-proportional error; feed_map is None without them."""
    t, feed, xh, x, omegas, amp, phase = _cutting_like()
    rms = {}
    for fh in (False, True):
        m = HybridModel(2, 30, internal_model_omegas=omegas, ts=TS, feed_harmonics=fh).fit(xh[:1500], x[:1500], feed[:1500] if fh else None)
        errs = []
        for k in range(1500, xh.size - 90, 30):
            f = feed[k: k + 90] if fh else None
            p = m.predict(xh[k: k + 90], f)
            A, c = m.affine_map(90)
            B = m.feed_map(90)
            assert (B is None) == (not fh)
            q = A @ xh[k: k + 90] + c + (B @ feed[k: k + 90] if fh else 0.0)
            assert np.max(np.abs(p - q)) <= 1e-9 * max(1.0, np.abs(p).max())
            errs.append(np.mean((p - x[k: k + 90]) ** 2))
            m.partial_fit(xh[k: k + 30], x[k: k + 30], feed[k: k + 30] if fh else None)
        rms[fh] = float(np.sqrt(np.mean(errs)))
        if fh:
            w = m.W_[-4:]  # sin ω1, sin ω2, cos ω1, cos ω2: a sin(ωt + φ) = a cos φ sin ωt + a sin φ cos ωt
            np.testing.assert_allclose(np.hypot(w[:2], w[2:]), amp, rtol=0.05)
            np.testing.assert_allclose(np.arctan2(w[2:], w[:2]), phase, atol=0.05)
    assert rms[True] * 3 < rms[False], rms


def test_a_run_starts_with_the_feed_harmonics_forgotten_and_refuses_what_they_cannot_use():
    """start_run: the run's time back to 0, the feed harmonics' weights 0 and their covariance the
    ridge prior, uncorrelated with the rest (the other weights and their covariance unchanged);
    feed_harmonics without an internal model, or a batch without its path speed, is a TwinError."""
    t, feed, xh, x, omegas, _, _ = _cutting_like(n=1200)
    m = HybridModel(2, 10, internal_model_omegas=omegas, ts=TS, feed_harmonics=True).fit(xh[:600], x[:600], feed[:600])
    m.partial_fit(xh[600:900], x[600:900], feed[600:900])
    assert m.t_ == 900
    W, P = m.W_.copy(), m.P_.copy()
    m.start_run()
    assert m.t_ == 0 and np.all(m.W_[-4:] == 0) and np.array_equal(m.W_[:-4], W[:-4])
    np.testing.assert_array_equal(m.P_[-4:, -4:], np.eye(4) / m.ridge_lambda)
    assert np.all(m.P_[:-4, -4:] == 0) and np.array_equal(m.P_[:-4, :-4], P[:-4, :-4])
    with pytest.raises(TwinError, match="feed_harmonics: needs the internal model"):
        HybridModel(2, 10, feed_harmonics=True).fit(xh, x, feed)
    with pytest.raises(TwinError, match="give the batch's path speed feed_mm_s"):
        m.predict(xh[:30])
    with pytest.raises(TwinError, match="expected 30 finite path speeds"):
        m.partial_fit(xh[:30], x[:30], feed[:29])
    plain = HybridModel(2, 10, internal_model_omegas=omegas, ts=TS).fit(xh, x)
    assert plain.n_features == m.n_features - 4 and plain.feed_map(30) is None


def test_the_servo_maps_carry_the_feed_harmonics_as_a_map_of_p():
    """ServoPredictor.maps with a feed-harmonic twin: ``T x_d + T0 + Tp p`` over the horizon equals
    the twin's prediction A x̂ + B F + c where F is the path speed of [the known p, the plan, at
    rest after it] (L / Ts times its differences), to 1e-9; and learn() predicts the window it runs
    with the map it planned with, its path speed included."""
    import workbench.feedrate.servo as sv

    t, feed, xh, x, omegas, _, _ = _cutting_like(n=1200)
    models = {a: Discrete([0.0, 0.05, 0.04], [1.0, -1.6, 0.69], TS) for a in "xy"}
    twins = {a: HybridModel(2, 10, internal_model_omegas=omegas, ts=TS, feed_harmonics=True).fit(xh, x, feed) for a in "xy"}
    L = 50.0
    s = sv.ServoPredictor(models, ts=TS, x0_mm=np.zeros(2), n_w=30, n_h=60, n_rest=30, n_ahead=30, twins=twins, length_mm=L)
    rng = np.random.default_rng(2)
    p_known = np.cumsum(np.full(31, 0.001))  # the sample before the queued window, then the queued window
    x_known = np.column_stack([p_known[1:] * L] * 2)
    plan = p_known[-1] + np.cumsum(rng.uniform(0.0, 0.002, 60))
    maps = s.maps(x_known, p_known)
    n = 30 + 60 + 30
    p_all = np.concatenate([p_known, plan, np.full(30, plan[-1])])
    f_all = L / TS * np.diff(p_all)  # (n,) the path speed of every row
    xd = rng.normal(size=60)
    for i, a in enumerate("xy"):
        T, T0, Tp = maps[a]
        assert Tp.shape == T.shape == (90, 60)
        # the same prediction with the feed part through feed_map over every row, the x̂ part as maps() builds it
        B = twins[a].feed_map(n)
        T_, T0_, _ = sv.ServoPredictor(models, ts=TS, x0_mm=np.zeros(2), n_w=30, n_h=60, n_rest=30, n_ahead=30, twins={k: _without_feed(v) for k, v in twins.items()}, length_mm=L).maps(x_known, p_known)[a]
        ref = T_ @ xd + T0_ + (B @ f_all)[30:]
        got = T @ xd + T0 + Tp @ plan
        assert np.max(np.abs(got - ref)) <= 1e-9 * max(1.0, np.abs(ref).max())
    xc, xp = s.commands(np.column_stack([np.linspace(0, 1, s.pre["x"].preview)] * 2))
    p_w = p_known  # the window run next is the queued one
    expect = np.column_stack([twins[a].predict(xp[:, i], L / TS * np.diff(p_w)) for i, a in enumerate("xy")])
    got = s.learn(xp, xp + 0.001, p_w)
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-9 * max(1.0, np.abs(expect).max()))


def _without_feed(m: HybridModel) -> HybridModel:
    """A copy of a fitted feed-harmonic twin whose feed part is dropped (its other weights kept): its
    affine map is the x̂ part of the original's prediction."""
    import copy

    c = copy.deepcopy(m)
    c.feed_harmonics = False
    c.W_ = c.W_[:-4]
    c.P_ = c.P_[:-4, :-4]
    return c


def test_the_friction_feature_predicts_coulomb_friction_at_reversals_and_its_map_is_exact_at_its_reference():
    """With friction_feature the twin predicts a Coulomb friction error (a sign of the axis velocity,
    low-passed) over 90-sample horizons that cross reversals over 5x better than the seed's twin
    (measured 1.4 against 14.3 µm), the known answer a friction level of 40 µm; affine_map at a
    reference x̂ equals predict of that x̂ to 1e-9 (the feature is not linear in x̂: at another x̂
    moving the same way the feature is the same sign) and refuses to go without one."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(0)
    n = 5000
    v = 20.0 * np.sin(2 * np.pi * 0.5 * np.arange(n) * TS)  # a reversal every second
    xh = np.cumsum(v) * TS
    x = xh + lfilter([0.2], [1.0, -0.8], -0.04 * np.tanh(v / 0.5)) + 5e-4 * rng.normal(size=n)
    rms = {}
    for ff in (False, True):
        m = HybridModel(2, 30, ts=TS, friction_feature=ff).fit(xh[:1500], x[:1500])
        errs = []
        for k in range(1500, n - 90, 30):
            p = m.predict(xh[k: k + 90])
            A, c = m.affine_map(90, xh[k: k + 90] if ff else None)
            assert np.max(np.abs(A @ xh[k: k + 90] + c - p)) <= 1e-9 * max(1.0, np.abs(p).max())
            errs.append(np.mean((p - x[k: k + 90]) ** 2))
            m.partial_fit(xh[k: k + 30], x[k: k + 30])
        rms[ff] = float(np.sqrt(np.mean(errs)))
    assert rms[True] * 5 < rms[False], rms
    with pytest.raises(TwinError, match="friction feature: give x_hat_ref"):
        m.affine_map(30)
    assert HybridModel(2, 30, ts=TS).n_features + 1 == m.n_features
