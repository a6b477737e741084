"""Impact-test FRFs and modal fits against known truth (issue 36): FRFs synthesized from known modes,
impacts simulated through known systems, H1/H2 under input and output noise, and the shared real
impact test (its time series against the acquisition software's FRF table)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from workbench.errors import IdentificationError, LogDataError
from workbench.identify.impact import (
    added_damping_ratio,
    convert_frf,
    detect_hits,
    impact_frf,
    io_frf,
    usable_band_hz,
)
from workbench.identify.modal import Mode, discrete_model, fit_modes, lsfd, modal_figure, noise_rms, peak_picking, refine, synthesize

REAL = Path(__file__).resolve().parents[1] / "datasets" / "real" / "impact"

# three well separated modes: (f_hz, zeta, residue of the receptance in m/N rad/s)
TRUTH = [(300.0, 0.02, (1 + 2j) * 1e-3), (720.0, 0.01, (-0.5 + 1j) * 1e-3), (1300.0, 0.03, (3 - 1j) * 1e-3)]


def truth_poles(truth=TRUTH):
    return [Mode.of_f_zeta(f, z).pole for f, z, _ in truth], [r for *_, r in truth]


def noisy(h, rng, share):
    """``h`` plus complex white noise of rms ``share`` times the mean |h|."""
    scale = share * np.mean(np.abs(h[np.isfinite(h)]))
    return h + scale * (rng.normal(size=h.size) + 1j * rng.normal(size=h.size)) / np.sqrt(2)


def check_modes(modes, truth, *, f_rel=0.005, zeta_rel=0.10, residue_rel=None):
    assert len(modes) == len(truth), [(m.f_hz, m.damping_ratio) for m in modes]
    for m, (f, z, r) in zip(modes, truth):
        assert abs(m.f_hz - f) <= f_rel * f, (m.f_hz, f)
        assert abs(m.damping_ratio - z) <= zeta_rel * z, (m.damping_ratio, z)
        if residue_rel is not None:
            assert abs(m.residue - r) <= residue_rel * abs(r), (m.residue, r)


# ------------------------------------------------------------------ modal fit on synthesized FRFs


def test_lscf_fits_back_three_modes_from_a_noisy_receptance():
    rng = np.random.default_rng(36)
    f_hz = np.arange(0.0, 2000.5, 0.5)
    poles, res = truth_poles()
    h = noisy(synthesize(f_hz, poles, res, kind="receptance"), rng, 0.01)
    fit = fit_modes(f_hz, h, band_hz=(50.0, 1900.0), kind="receptance")
    check_modes(fit.modes, TRUTH, residue_rel=0.05)
    assert fit.fit_error < 0.05
    assert all(m.orders_stable >= 10 for m in fit.modes)
    # the fitted model reproduces the noise-free FRF in the band
    m = (f_hz >= 50) & (f_hz <= 1900)
    clean = synthesize(f_hz, poles, res)
    assert np.median(np.abs(fit.h_fit[m] - clean[m]) / np.abs(clean[m])) < 0.01


@pytest.mark.parametrize("kind", ["mobility", "accelerance"])
def test_lscf_fits_the_same_modes_from_mobility_and_accelerance(kind):
    rng = np.random.default_rng(7)
    f_hz = np.arange(0.0, 2000.5, 0.5)
    poles, res = truth_poles()
    h = noisy(synthesize(f_hz, poles, res, kind=kind), rng, 0.01)
    fit = fit_modes(f_hz, h, band_hz=(50.0, 1900.0), kind=kind)
    check_modes(fit.modes, TRUTH, residue_rel=0.05)


def test_modes_outside_the_band_go_to_the_residual_terms():
    # a mode below (80 Hz) and one above (3000 Hz) the band: the band's three modes are still found
    truth = [(80.0, 0.02, 4e-3 + 0j), *TRUTH, (3000.0, 0.02, 20e-3 + 0j)]
    poles, res = truth_poles(truth)
    f_hz = np.arange(0.0, 4000.5, 0.5)
    h = noisy(synthesize(f_hz, poles, res), np.random.default_rng(1), 0.005)
    fit = fit_modes(f_hz, h, band_hz=(200.0, 1600.0))
    check_modes(fit.modes, TRUTH, residue_rel=0.10)
    assert fit.upper_residual != 0.0 and fit.lower_residual != 0.0
    # LR and UR do not describe these out-of-band modes' shape (misfit 25 %, the noise 0.5 %): the
    # refinement is not run by default; forced, it moves the in-band poles to absorb that misfit
    # (measured: 300 Hz damping 1.79 % for 2 %, 1300 Hz 2.63 % for 3 %, residues 14-15 % off (7-8 %
    # unrefined), misfit 24.7 % -> 23.7 %)
    assert not fit.settings["refined"]
    forced = fit_modes(f_hz, h, band_hz=(200.0, 1600.0), refine_poles=True)
    assert forced.settings["refined"] and forced.fit_error < fit.fit_error
    check_modes(forced.modes, TRUTH, f_rel=0.005, zeta_rel=0.15, residue_rel=0.20)


def test_stabilization_rule_finds_eight_close_modes_in_noise():
    # a layout like a tool-tip FRF's: eight modes, 1 to 10 % damping, some 5 % apart; noise 3 % of the mean |h|
    rng = np.random.default_rng(8)
    layout = [(295, 0.045, 0.3), (790, 0.10, 0.4), (1060, 0.033, 3.0), (1250, 0.055, 0.5), (1810, 0.017, 0.3), (1935, 0.03, 0.8), (2613, 0.02, 1.0), (2730, 0.03, 0.5)]
    truth = [(f, z, -1j * c * 1e-7 * 2 * np.pi * f * z * np.exp(1j * rng.uniform(-0.3, 0.3))) for f, z, c in layout]
    poles, res = truth_poles(truth)
    f_hz = np.arange(0.0, 5001.0)
    h = noisy(synthesize(f_hz, poles, res), rng, 0.03)
    fit = fit_modes(f_hz, h, band_hz=(69.0, 3308.0))
    check_modes(fit.modes, truth, f_rel=0.005, zeta_rel=0.10, residue_rel=0.15)
    assert fit.settings["refined"]  # the misfit is the noise: the refinement ran


# broad (zeta 3-8 %) modes 4-7 % beside light ones, with driving-point residues (Im R < 0)
CLOSE = [(600.0, 0.005, 0.4), (640.0, 0.06, 1.0), (1000.0, 0.08, 2.0), (1045.0, 0.01, 0.5), (1500.0, 0.03, 1.0), (1570.0, 0.004, 0.3)]


def close_truth(rng):
    return [(f, z, -1j * c * 1e-7 * 2 * np.pi * f * z * np.exp(1j * rng.uniform(-0.3, 0.3))) for f, z, c in CLOSE]


@pytest.mark.parametrize("seed", [3, 4])
def test_broad_modes_beside_light_ones_come_back_with_their_residues(seed):
    rng = np.random.default_rng(seed)
    truth = close_truth(rng)
    poles, res = truth_poles(truth)
    f_hz = np.arange(0.0, 2500.0, 0.5)
    h = noisy(synthesize(f_hz, poles, res), rng, 0.02)
    fit = fit_modes(f_hz, h, band_hz=(300.0, 2000.0))
    check_modes(fit.modes, truth, f_rel=0.005, zeta_rel=0.10, residue_rel=0.10)
    assert fit.settings["refined"] and fit.settings["nonphysical_residues"] == 0
    # the refinement beats the diagram's poles on truth (measured, seeds 3 / 4: the largest damping
    # error 26 % / 27 % with the LSCF poles, 1.4 % / 1.9 % refined; residues 20 % / 17 % -> 1.8 % / 1.9 %)
    plain = fit_modes(f_hz, h, band_hz=(300.0, 2000.0), refine_poles=False)
    assert len(plain.modes) == len(truth)

    def worst(modes):
        return max(abs(m.damping_ratio - z) / z for m, (_, z, _) in zip(modes, truth)), max(abs(m.residue - r) / abs(r) for m, (*_, r) in zip(modes, truth))

    assert worst(fit.modes)[0] < worst(plain.modes)[0] and worst(fit.modes)[1] < worst(plain.modes)[1]
    assert fit.fit_error < plain.fit_error


def test_refine_recovers_the_poles_from_a_perturbed_start():
    rng = np.random.default_rng(12)
    truth = close_truth(rng)
    poles, res = truth_poles(truth)
    f_hz = np.arange(300.0, 2000.0, 0.5)
    h = synthesize(f_hz, poles, res, lower_residual=-20.0, upper_residual=2e-8)
    start = [Mode.of_f_zeta(f * (1 + 0.003 * (-1) ** k), z * 1.3).pole for k, (f, z, _) in enumerate(truth)]
    got, r, lr, ur, held = refine(f_hz, h, start)
    assert not held.any()
    np.testing.assert_allclose(got, poles, rtol=1e-6)
    np.testing.assert_allclose(r, res, rtol=1e-5)
    assert lr == pytest.approx(-20.0, rel=1e-4) and ur == pytest.approx(2e-8, rel=1e-4)


def test_noise_rms_is_the_white_part_of_a_smooth_frf():
    rng = np.random.default_rng(13)
    poles, res = truth_poles()
    f_hz = np.arange(0.0, 2000.0, 0.5)
    clean = synthesize(f_hz[1:], poles, res)
    sigma = 0.02 * np.mean(np.abs(clean))
    h = clean + sigma * (rng.normal(size=clean.size) + 1j * rng.normal(size=clean.size)) / np.sqrt(2)
    assert noise_rms(h) == pytest.approx(sigma, rel=0.05)  # sigma: the rms of the complex noise


def test_driving_point_drops_a_residue_of_the_wrong_sign():
    # a "mode" with Im R > 0 (as a transfer FRF may have, a driving point may not)
    truth = [(500.0, 0.02, -2e-4j), (900.0, 0.03, 1e-4j), (1400.0, 0.02, -3e-4j)]
    poles, res = truth_poles(truth)
    f_hz = np.arange(0.0, 2000.0, 1.0)
    h = noisy(synthesize(f_hz, poles, res), np.random.default_rng(14), 0.01)
    fit = fit_modes(f_hz, h, band_hz=(100.0, 1800.0))
    check_modes(fit.modes, truth, residue_rel=0.10)
    assert fit.settings["nonphysical_residues"] == 1
    dp = fit_modes(f_hz, h, band_hz=(100.0, 1800.0), driving_point=True)
    assert len(dp.modes) == 2 and dp.settings["driving_point"]
    check_modes(dp.modes, [truth[0], truth[2]], f_rel=0.005, zeta_rel=0.2)  # the left-out mode's FRF now bends them a little
    assert dp.fit_error > fit.fit_error


def test_usable_band_is_the_first_run_above_20_db():
    f_hz = np.arange(0.0, 1000.0)
    q = np.full(f_hz.size, 10.0)
    q[50:400] = 40.0
    q[200] = -5.0  # an antiresonance: one bin, smoothed over
    q[700:900] = 60.0  # a later run (e.g. the anti-aliasing stop band) is not excitation
    assert usable_band_hz(f_hz, q) == (50.0, 399.0)
    with pytest.raises(IdentificationError, match="20 dB"):
        usable_band_hz(f_hz, np.zeros(f_hz.size))


def test_n_modes_keeps_the_most_stable_columns():
    f_hz = np.arange(0.0, 2000.5, 0.5)
    poles, res = truth_poles()
    h = noisy(synthesize(f_hz, poles, res), np.random.default_rng(2), 0.01)
    fit = fit_modes(f_hz, h, band_hz=(50.0, 1900.0), n_modes=3)
    check_modes(fit.modes, TRUTH)
    diagram = fit.stabilization
    assert diagram.orders[0] == 1 and diagram.orders[-1] == 30
    assert len(diagram.poles) == len(diagram.stable) == 30


def test_peak_picking_gives_the_half_power_damping_of_separated_modes():
    f_hz = np.arange(0.0, 2000.05, 0.1)
    poles, res = truth_poles()
    h = synthesize(f_hz, poles, res)
    modes = peak_picking(f_hz, h, band_hz=(50.0, 1900.0))
    # half-power on |h| of a mode among others: frequency within 0.5 %, damping within 10 %
    check_modes(modes, TRUTH, f_rel=0.005, zeta_rel=0.10)
    fit = fit_modes(f_hz, h, band_hz=(50.0, 1900.0), method="peak")
    assert len(fit.modes) == 3 and fit.stabilization is None


def test_lsfd_with_the_true_poles_returns_the_true_residues():
    f_hz = np.arange(1.0, 2000.0, 1.0)
    poles, res = truth_poles()
    h = synthesize(f_hz, poles, res, lower_residual=-50.0, upper_residual=1e-7)
    got, lr, ur = lsfd(f_hz, h, poles)
    np.testing.assert_allclose(got, res, rtol=1e-8)
    assert lr == pytest.approx(-50.0, rel=1e-6) and ur == pytest.approx(1e-7, rel=1e-6)


def test_discrete_model_matches_the_continuous_modes_well_below_nyquist():
    f_hz = np.arange(0.0, 2000.5, 0.5)
    poles, res = truth_poles()
    fit = fit_modes(f_hz, synthesize(f_hz, poles, res), band_hz=(50.0, 1900.0), lower_residual=False)
    ts = 1.0 / 20000.0
    g = discrete_model(fit, ts)
    assert g.dt == ts
    f_chk = np.array([100.0, 300.0, 720.0, 1300.0])
    resp = np.array([complex(g(np.exp(1j * 2 * np.pi * f * ts))) for f in f_chk])
    cont = synthesize(f_chk, [m.pole for m in fit.modes], [m.residue for m in fit.modes], upper_residual=fit.upper_residual)
    # a zero-order hold delays by half a period: compare magnitudes (the phase lags by omega ts / 2)
    np.testing.assert_allclose(np.abs(resp), np.abs(cont), rtol=0.05)


def test_figure_has_magnitude_phase_and_coherence():
    f_hz = np.arange(0.0, 2000.5, 0.5)
    poles, res = truth_poles()
    fit = fit_modes(f_hz, synthesize(f_hz, poles, res), band_hz=(50.0, 1900.0))
    fig = modal_figure(fit, coherence=np.ones(f_hz.size), reference=peak_picking(f_hz, fit.h, band_hz=(50, 1900)))
    assert type(fig).__name__ == "Figure" and len(fig.axes) == 4  # three panels and the diagram's axis


def test_bad_modal_inputs_raise_identification_errors():
    f_hz = np.arange(0.0, 100.0)
    with pytest.raises(IdentificationError, match="same length"):
        fit_modes(f_hz, np.ones(5, dtype=complex))
    with pytest.raises(IdentificationError, match="finite FRF points"):
        fit_modes(f_hz, np.ones(f_hz.size, dtype=complex), band_hz=(10.0, 12.0))
    with pytest.raises(IdentificationError, match="kind"):
        fit_modes(f_hz, np.ones(f_hz.size, dtype=complex), kind="compliance")
    with pytest.raises(IdentificationError, match="method"):
        fit_modes(f_hz, np.ones(f_hz.size, dtype=complex), method="ssi")


# ------------------------------------------------------------------ simulated impacts


RATE_HZ = 25600.0


def half_sine(n, start, width, peak_n):
    f = np.zeros(n)
    k = np.arange(width)
    f[start : start + width] = peak_n * np.sin(np.pi * (k + 0.5) / width)
    return f


def simulate(force_n, truth, *, rate_hz=RATE_HZ, kind="acceleration"):
    """The response of the modal model ``truth`` to ``force_n``: exact for a force held constant over
    each sample (ZOH), from the continuous state space."""
    import control

    poles, res = truth_poles(truth)
    num, den = np.array([0.0]), np.array([1.0])
    for s, r in zip(poles, res):
        n2 = np.array([2 * r.real, -2 * (r * np.conj(s)).real])
        d2 = np.array([1.0, -2 * s.real, abs(s) ** 2])
        num = np.polyadd(np.polymul(num, d2), np.polymul(n2, den))
        den = np.polymul(den, d2)
    p = {"displacement": 0, "velocity": 1, "acceleration": 2}[kind]
    num = np.polymul(num, np.concatenate([[1.0], np.zeros(p)]))
    g = control.sample_system(control.tf(num, den), 1.0 / rate_hz, method="zoh")
    t = np.arange(force_n.size) / rate_hz
    return control.forced_response(g, T=t, U=force_n).outputs, g


def zoh_truth(g, f_hz, rate_hz=RATE_HZ):
    return np.array([complex(g(np.exp(1j * 2 * np.pi * f / rate_hz))) for f in f_hz])


SDOF2 = [(250.0, 0.02, -2e-3j), (900.0, 0.015, -1e-3j)]


def test_impact_on_a_known_two_dof_system_gives_its_frf_and_modes():
    rng = np.random.default_rng(11)
    n = int(RATE_HZ)  # 1 s
    force = half_sine(n, 200, 8, 150.0)  # 0.31 ms pulse: its spectrum first vanishes at 4.8 kHz
    acc, g = simulate(force, SDOF2)
    acc = acc + rng.normal(scale=1e-3 * np.abs(acc).max(), size=n)
    force_meas = force + rng.normal(scale=1e-3 * force.max(), size=n)
    frf = impact_frf(force_meas, acc, rate_hz=RATE_HZ, output="accelerance")
    assert len(frf.hits) == 1 and frf.unit == "m/s²/N" and np.all(frf.coherence == 1.0)
    band = (50.0, 2000.0)
    m = (frf.f_hz >= band[0]) & (frf.f_hz <= band[1])
    exact = zoh_truth(g, frf.f_hz[m])  # the sampled system's FRF, which the DFT ratio estimates
    assert np.median(np.abs(frf.h[m] - exact) / np.abs(exact)) < 0.05  # noise: 0.1 % of the peak on the whole second
    rec = convert_frf(frf.h, frf.f_hz, source="accelerance", target="receptance")
    fit = fit_modes(frf.f_hz, rec, band_hz=band, kind="receptance")
    check_modes(fit.modes, SDOF2, f_rel=0.005, zeta_rel=0.10)


def test_exponential_window_damping_is_removed_exactly():
    # a lightly damped mode that has not died out at the end of a 0.25 s record: leakage without a window
    truth = [(400.0, 0.002, -1e-3j)]
    n = int(0.25 * RATE_HZ)
    force = half_sine(n, 50, 16, 100.0)
    acc, g = simulate(force, truth)
    decay = np.log(100.0) / 0.25  # the window falls to 1 % at the record's end
    frf = impact_frf(force, acc, rate_hz=RATE_HZ, output="receptance", exp_decay_1_s=decay)
    assert frf.exp_decay_1_s == decay
    # the windowed FRF is H(s + a): for the sampled system G(z), G(z exp(a ts)) exactly
    band = (200.0, 700.0)
    m = (frf.f_hz >= band[0]) & (frf.f_hz <= band[1])
    jw = 1j * 2 * np.pi * frf.f_hz[m]
    shifted = np.array([complex(g(np.exp((w + decay) / RATE_HZ))) for w in jw]) / jw**2  # accelerance -> receptance
    # to 0.3 %: what the windowed response still holds at the record's end (1 % of e^-1.25)
    assert np.median(np.abs(frf.h[m] - shifted) / np.abs(shifted)) < 0.005
    windowed = fit_modes(frf.f_hz, frf.h, band_hz=band)
    corrected = fit_modes(frf.f_hz, frf.h, band_hz=band, exp_decay_1_s=decay)
    # the window's added damping: zeta' - zeta = a / omega_n for light damping
    added = windowed.modes[0].damping_ratio - corrected.modes[0].damping_ratio
    assert added == pytest.approx(float(added_damping_ratio(decay, 400.0)), rel=0.01)
    # the residue within 10 %: the zero-order hold's half-sample delay is 5 % of phase at 400 Hz
    check_modes(corrected.modes, truth, f_rel=0.002, zeta_rel=0.10, residue_rel=0.10)
    # without the window, leakage: the FRF is far off the system's, its damping too
    plain = impact_frf(force, acc, rate_hz=RATE_HZ, output="receptance")
    unshifted = np.array([complex(g(np.exp(w / RATE_HZ))) for w in jw]) / jw**2
    assert np.median(np.abs(plain.h[m] - unshifted) / np.abs(unshifted)) > 0.05


def test_several_hits_are_averaged_and_a_double_hit_is_flagged():
    rng = np.random.default_rng(5)
    n = int(2.0 * RATE_HZ)
    force = np.zeros(n)
    starts = [1000, 13000, 26000, 39000]
    for k, a in enumerate(starts):
        force += half_sine(n, a, 8, 100.0 + 20 * k)
    force += half_sine(n, 39000 + 120, 15, 30.0)  # the fourth hit bounces 4 ms later
    acc, g = simulate(force, SDOF2)
    acc = acc + rng.normal(scale=2e-3 * np.abs(acc).max(), size=n)
    hits = detect_hits(force + rng.normal(scale=0.05, size=n), rate_hz=RATE_HZ)
    assert [h.double for h in hits] == [False, False, False, True, True]
    assert [h.start for h in hits[:4]] == pytest.approx(starts, abs=2)
    assert hits[1].peak_n == pytest.approx(120.0, rel=0.02)
    frf = impact_frf(force, acc, rate_hz=RATE_HZ, output="accelerance", hits=hits)
    assert frf.settings["hits_used"] == 3  # the double hit is left out
    m = (frf.f_hz > 50) & (frf.f_hz < 2000)
    assert 0.2 < np.median(frf.coherence[m]) < 1.0  # noise shows in the coherence over 3 records
    exact = zoh_truth(g, frf.f_hz[m])
    assert np.median(np.abs(frf.h1[m] - exact) / np.abs(exact)) < 0.05
    with pytest.raises(IdentificationError, match="double hits"):
        impact_frf(force, acc, rate_hz=RATE_HZ, hits=[h for h in hits if h.double])


def test_kinds_convert_by_j_omega():
    f_hz = np.array([0.0, 10.0, 100.0])
    acc = np.array([1.0, 2.0 + 1j, -3.0])
    rec = convert_frf(acc, f_hz, source="accelerance", target="receptance")
    assert np.isnan(rec[0])
    np.testing.assert_allclose(rec[1:], acc[1:] / (1j * 2 * np.pi * f_hz[1:]) ** 2)
    mob = convert_frf(acc, f_hz, source="accelerance", target="mobility")
    np.testing.assert_allclose(convert_frf(mob, f_hz, source="mobility", target="receptance")[1:], rec[1:])
    np.testing.assert_allclose(convert_frf(rec, f_hz, source="receptance", target="accelerance")[1:], acc[1:])


def test_broken_impact_inputs_raise_typed_errors():
    f = half_sine(2000, 100, 20, 50.0)
    y = np.zeros(2000)
    bad = f.copy()
    bad[7] = np.nan
    with pytest.raises(LogDataError, match="index 7"):
        impact_frf(bad, y, rate_hz=RATE_HZ)
    with pytest.raises(LogDataError, match="same clock"):
        impact_frf(f, y[:-1], rate_hz=RATE_HZ)
    with pytest.raises(IdentificationError, match="no sample above"):
        detect_hits(np.zeros(100), rate_hz=RATE_HZ)
    with pytest.raises(IdentificationError, match="response_kind"):
        impact_frf(f, y, rate_hz=RATE_HZ, response_kind="jerk")
    with pytest.raises(IdentificationError, match="past the trace"):
        impact_frf(f, y, rate_hz=RATE_HZ, record_s=1.0)


# ------------------------------------------------------------------ H1 / H2 under noise (io_frf)


def test_h1_and_h2_are_biased_as_theory_says():
    """Input noise biases |H1| low by 1 / (1 + N_uu / S_uu) and leaves H2 unbiased; output noise
    leaves H1 unbiased and biases |H2| high where the coherence is low."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(123)
    rate_hz, n = 1000.0, 200_000
    b, a = [0.2, 0.1], [1.0, -1.2, 0.5]  # a resonant discrete system
    u = rng.normal(size=n)
    y = lfilter(b, a, u)
    # input noise: the measured input is u + n_u with var(n_u) = 0.25 var(u)
    frf = io_frf(u + rng.normal(scale=0.5, size=n), y, rate_hz=rate_hz, segment_s=1.0)
    z = np.exp(1j * 2 * np.pi * frf.f_hz / rate_hz)
    g = np.polyval(b[::-1], 1 / z) / np.polyval(a[::-1], 1 / z)
    k = (frf.f_hz > 5) & (frf.f_hz < 495)
    assert np.median(np.abs(frf.h1[k]) / np.abs(g[k])) == pytest.approx(1 / 1.25, rel=0.02)
    assert np.median(np.abs(frf.h2[k]) / np.abs(g[k])) == pytest.approx(1.0, rel=0.02)
    # output noise of about the output's rms
    frf = io_frf(u, y + rng.normal(scale=np.std(y), size=n), rate_hz=rate_hz, segment_s=1.0, estimator="H2")
    assert np.median(np.abs(frf.h1[k]) / np.abs(g[k])) == pytest.approx(1.0, rel=0.02)
    # H2 = S_yy / S_yu = G (1 + N_yy / (|G|^2 S_uu)) = G / coherence: biased high where the coherence is low
    low = k & (frf.coherence < 0.5)
    assert low.sum() > 50
    ratio = np.abs(frf.h[low]) / np.abs(g[low])
    assert np.median(ratio) > 2.0
    assert np.median(ratio * frf.coherence[low]) == pytest.approx(1.0, rel=0.1)
    assert frf.unit == "y/u"


# ------------------------------------------------------------------ the shared real impact test


@pytest.fixture(scope="module")
def real():
    ts = np.loadtxt(REAL / "impact_tool_tip_time_series.txt")
    tab = np.loadtxt(REAL / "frf_tool_tip_point1.txt")
    rate_hz = (ts.shape[0] - 1) / (ts[-1, 0] - ts[0, 0])
    frf = impact_frf(ts[:, 1], ts[:, 2], rate_hz=rate_hz, output="receptance")
    return frf, tab[:, 0], tab[:, 1] + 1j * tab[:, 2]


def test_real_impact_has_one_clean_hit(real):
    frf, *_ = real
    (hit,) = frf.hits
    assert not hit.double
    assert hit.peak_n == pytest.approx(249.74, abs=0.01)  # the file's largest force sample
    assert 1e-3 < hit.duration_s < 2e-3
    assert np.all(frf.coherence == 1.0)  # one hit: no coherence to be had


def test_real_impact_frf_agrees_with_the_exported_table(real):
    frf, f_tab, h_tab = real
    lo, hi = usable_band_hz(frf.f_hz, frf.snr_db)
    # measured on this file: 69-3308 Hz (the accelerometer's offset shift spoils below, the force's
    # spectrum is 40 dB down above)
    assert 30 < lo < 150 and 3000 < hi < 3600
    np.testing.assert_allclose(frf.f_hz[: f_tab.size], f_tab)  # both are the 1 s record's 1 Hz grid
    m = (f_tab >= lo) & (f_tab <= hi)
    ratio = frf.h[: f_tab.size][m] / h_tab[m]
    assert np.median(np.abs(ratio)) == pytest.approx(1.0, abs=0.01)  # measured 1.004
    assert np.median(np.abs(np.angle(ratio, deg=True))) < 2.0  # measured 0.6 deg
    # the modes both fits find (within 2 %) agree within 0.5 % in frequency and 30 % in damping;
    # measured: 9 modes in the table, 8 in the impact FRF (its 2054 Hz column is stable in too few orders)
    fit_t = fit_modes(f_tab, h_tab, band_hz=(lo, hi))
    fit_i = fit_modes(frf.f_hz, frf.h, band_hz=(lo, hi))
    pairs = [(m_t, min(fit_i.modes, key=lambda q: abs(q.f_hz - m_t.f_hz))) for m_t in fit_t.modes]
    pairs = [(a, b) for a, b in pairs if abs(b.f_hz - a.f_hz) <= 0.02 * a.f_hz]
    assert len(pairs) >= 7
    for m_t, m_i in pairs:
        assert abs(m_i.f_hz - m_t.f_hz) <= 0.005 * m_t.f_hz
        assert abs(m_i.damping_ratio - m_t.damping_ratio) <= 0.3 * m_t.damping_ratio
    # the fit explains the FRF (measured 6.3 % and 10.5 % rms; 42 % with the rule that kept only the
    # columns stable in half the best column's orders), and every residue has a driving point's sign
    assert fit_t.fit_error < 0.10 and fit_i.fit_error < 0.15
    assert fit_t.settings["nonphysical_residues"] == fit_i.settings["nonphysical_residues"] == 0
    # the resonances the magnitude shows, broad ones included (measured 295, 792, 1074, 1244, 1811,
    # 1934, 2054, 2614, 2731 Hz)
    for f in (295, 792, 1074, 1244, 1811, 1934, 2614, 2731):
        assert any(abs(q.f_hz - f) <= 0.01 * f for q in fit_t.modes), f
    # the tool's two strongest modes, 1073 Hz and 2613 Hz, are among them (measured: 1073.4, 2612.7 Hz)
    assert any(abs(q.f_hz - 1073) < 10 for q in fit_t.modes) and any(abs(q.f_hz - 2613) < 15 for q in fit_t.modes)
    # peak picking sees the main peak at 1056 Hz in both
    for f, h in ((f_tab, h_tab), (frf.f_hz, frf.h)):
        assert any(abs(q.f_hz - 1056) <= 2 for q in peak_picking(f, h, band_hz=(lo, hi)))
