"""Modal fit of the shared impact test against an independent LSCF (pyEMA) and peak picking (issue 36).

Target: on the shared impact test (``datasets/real/impact/``: the time series and the acquisition
software's receptance table), every mode of ``workbench.identify.modal.fit_modes`` within 2 % in
frequency and 25 % in damping of an independent modal fit: pyEMA's LSCF (a port of sdypy-EMA).

Every setting is fixed before the figures are seen and is the same for all three estimates:
- the impact FRF: receptance, H1, force window, no exponential window (the response has died out
  long before the 1 s record ends), one hit found by ``detect_hits``;
- the band: ``usable_band_hz`` of the impact FRF's response SNR (first run >= 20 dB), used for the
  table too (the same test; the table has no coherence);
- ours: ``fit_modes`` defaults (LSCF orders 1..30, uniform weights, stabilization 1 % / 10 %,
  columns stable in 6 of the 30 orders that pass the gain test, LSFD residues, the nonlinear
  refinement when the misfit is within twice the noise; every figure of the rule from the
  synthetic study printed at the end, not from these files); pyEMA: ``Model(lower, upper, pol_order_high=30,
  frf_form="receptance")``, ``get_poles("lscf")``, then ``select_closest_poles`` at our mode
  frequencies (its non-interactive path: it returns the stable pole of *its* diagram nearest
  each frequency, its own f and zeta: the reference the pass/fail is against); peak picking: the
  half-power estimate nearest each mode.
- Added after the first run showed pyEMA's pick and ours apart in damping (it does not change the
  pass/fail): the spread of each diagram's damping around the mode, ours (the IQR over the orders
  the mode is stable in) and pyEMA's (median and IQR of its stable poles within 1 % of its pick),
  to show how well either diagram fixes the damping.
- Added with issue 36's revision of the choice of modes (a diagnostic, not the pass/fail): ours
  against the median of pyEMA's stable poles near each mode, and the fit error of ours with the
  refinement forced; the synthetic study compares the rule before the revision, the rule after
  without and with the refinement, and ``zeta_tol`` 5 %.

Run:  python benchmarks/bench_modal_pyema.py
Record: python benchmarks/record.py bench_modal_pyema
Needs pyEMA, which is not a project dependency: ``.venv/bin/pip install pyema`` (0.31.0 used here).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "datasets" / "real" / "impact"
F_TOL, ZETA_TOL = 0.02, 0.25  # the issue's target


def load_pyema():
    try:
        import pyEMA  # noqa: F401
    except ImportError:
        print("error: this benchmark needs pyEMA (not a project dependency); install it by hand:\n"
              "    .venv/bin/pip install pyema\n(0.31.0 was used for the record)", file=sys.stderr)
        sys.exit(2)
    import pyEMA

    return pyEMA


def pyema_modes(pyEMA, f_hz, h, band, approx_hz, order):
    """pyEMA's LSCF poles nearest ``approx_hz``: list of (f_hz, zeta); per pick, (count, median zeta, IQR of zeta)
    of its stable poles within 1 %; and its seconds."""
    t0 = time.perf_counter()
    model = pyEMA.Model(frf=np.nan_to_num(h)[None, :], freq=f_hz, lower=band[0], upper=band[1], pol_order_high=order, frf_form="receptance")
    with contextlib.redirect_stderr(io.StringIO()):  # its progress bars
        model.get_poles(method="lscf", show_progress=False)
        model.select_closest_poles(list(approx_hz))
    picked = [(float(f), float(z)) for f, z in zip(model.nat_freq, model.nat_xi)]
    elapsed = time.perf_counter() - t0
    # pyEMA's own diagram around each pick: its stable poles within 1 % (its criterion: f 0.1 %, zeta 5 %)
    with contextlib.redirect_stderr(io.StringIO()):
        fn, xi, test_fn, test_xi = pyEMA.stabilization._stabilization(model.all_poles, model.pol_order_high, err_fn=0.001, err_xi=0.05)
    stable = (test_fn > 0) & (test_xi > 0) & (xi > 0)
    spread = []
    for f, _ in picked:
        near = stable & (np.abs(fn - f) <= 0.01 * f)
        z = xi[near]
        spread.append((int(z.size), float(np.median(z)) if z.size else float("nan"), float(np.subtract(*np.percentile(z, [75, 25]))) if z.size else float("nan")))
    return picked, spread, elapsed


def report(name, f_hz, h, band, pyEMA, order):
    from workbench.identify.modal import fit_modes, peak_picking

    t0 = time.perf_counter()
    fit = fit_modes(f_hz, h, band_hz=band, kind="receptance", max_modes=order)
    t_ours = time.perf_counter() - t0
    pp = peak_picking(f_hz, h, band_hz=band)
    ref, spread, t_ref = pyema_modes(pyEMA, f_hz, h, band, [m.f_hz for m in fit.modes], order)
    print(f"\n{name}: band {band[0]:g}-{band[1]:g} Hz, {len(fit.modes)} modes (ours, LSCF+LSFD, {t_ours:.2f} s; "
          f"fit error {fit.fit_error:.1%} rms, {fit.fit_error_median:.1%} median); pyEMA LSCF {t_ref:.2f} s; peak picking {len(pp)} peaks")
    print(f"  {'ours f Hz':>9} {'zeta %':>7} {'stable':>6} {'IQR %':>5} | {'pyEMA f':>8} {'zeta %':>7} {'df %':>6} {'dzeta %':>7} {'pass':>4} |"
          f" {'peak f':>7} {'zeta %':>7} {'df %':>6} {'dzeta %':>7} {'pass':>4}")
    passed = 0
    for m, (fr, zr) in zip(fit.modes, ref):
        df, dz = (m.f_hz - fr) / fr, (m.damping_ratio - zr) / zr
        ok = abs(df) <= F_TOL and abs(dz) <= ZETA_TOL
        passed += ok
        near = min(pp, key=lambda p: abs(p.f_hz - m.f_hz)) if pp else None
        if near is not None:
            pdf, pdz = (m.f_hz - near.f_hz) / near.f_hz, (m.damping_ratio - near.damping_ratio) / near.damping_ratio
            pok = abs(pdf) <= F_TOL and abs(pdz) <= ZETA_TOL
            ptxt = f"{near.f_hz:7.1f} {100 * near.damping_ratio:7.2f} {100 * pdf:+6.2f} {100 * pdz:+7.1f} {'yes' if pok else 'NO':>4}"
        else:
            ptxt = "      -"
        print(f"  {m.f_hz:9.1f} {100 * m.damping_ratio:7.2f} {m.orders_stable:6d} {100 * m.damping_spread:5.0f} | {fr:8.1f} {100 * zr:7.2f} {100 * df:+6.2f} {100 * dz:+7.1f} {'yes' if ok else 'NO':>4} | {ptxt}")
    print(f"  against pyEMA (select_closest_poles, the reference): {passed} of {len(fit.modes)} modes within {F_TOL:.0%} in f and {ZETA_TOL:.0%} in zeta")
    s = fit.settings
    print(f"  ours: {s['min_orders']} of {s['max_modes']} orders and the gain test; residues with Im R >= 0: {s['nonphysical_residues']}; "
          f"refinement {'run' if s['refined'] else 'not run'} (misfit rms {np.sqrt(np.mean(np.abs(fit.h - fit.h_fit)[(f_hz >= fit.band_hz[0]) & (f_hz <= fit.band_hz[1])] ** 2)) / s['noise_rms']:.1f} x the noise's, "
          f"runs by default at <= 2); forced: fit error {fit_modes(f_hz, h, band_hz=band, kind='receptance', max_modes=order, refine_poles=True).fit_error:.1%} rms")
    print("  diagnostic, not the pass/fail: the spread of each diagram's damping around the mode (pyEMA: its stable poles within 1 %: count, median, IQR)")
    diag = 0
    for m, (fr, _), (cnt, zmed, ziqr) in zip(fit.modes, ref, spread):
        dzm = (m.damping_ratio - zmed) / zmed if cnt else float("nan")
        diag += bool(cnt) and abs(dzm) <= ZETA_TOL and abs(m.f_hz - fr) <= F_TOL * fr
        print(f"    {m.f_hz:7.1f} Hz  ours {m.orders_stable:2d} orders, IQR {100 * m.damping_spread:3.0f} % of zeta | "
              f"pyEMA {cnt:2d} poles, median {100 * zmed:5.2f} %, IQR {100 * ziqr / zmed if cnt else float('nan'):3.0f} % of it; ours {100 * dzm:+6.1f} % from that median")
    print(f"    (diagnostic: {diag} of {len(fit.modes)} within {ZETA_TOL:.0%} of the median of pyEMA's stable poles)")
    print("  peak picking's peaks: " + ", ".join(f"{p.f_hz:.0f} Hz ({100 * p.damping_ratio:.1f} %)" for p in pp))
    return fit, passed


def _old_rule(f_hz, h, band):
    """The selection rule before issue 36's revision, for the study: columns stable in half as many
    orders as the most stable one (and two at least), residues by LSFD; returns (poles, residues, LR, UR)."""
    from workbench.identify import modal

    m = (f_hz >= band[0]) & (f_hz <= band[1])
    diagram = modal.lscf_poles(f_hz[m], h[m], max_modes=30)
    saved = modal.MIN_ORDERS_SHARE, modal.MIN_ORDERS
    modal.MIN_ORDERS_SHARE, modal.MIN_ORDERS = 0.0, 2  # every column stable in 2 orders or more, with its count
    try:
        cols = modal.choose_poles(diagram)
    finally:
        modal.MIN_ORDERS_SHARE, modal.MIN_ORDERS = saved
    best = max((c[1] for c in cols), default=0)
    poles = [c[0] for c in cols if c[1] >= 0.5 * best]
    res, lr, ur = modal.lsfd(f_hz[m], h[m], poles)
    return poles, res, lr, ur


def synthetic_study(seeds: int) -> None:
    """The choice of modes and the refinement on synthetic truth: on ``seeds`` driving-point
    receptances (half with the tool-tip-like layout of 8 modes: broad 790 Hz (zeta 10 %) and
    1250 Hz (5.5 %) beside the strong 1060 Hz, 1810/1935 Hz and 2613/2730 Hz 5-7 % apart; half with 6
    random modes, 150-3200 Hz, zeta 0.5-6 %) with complex white noise of 3, 10, 20 % of the mean |h|:
    how many known modes each variant finds (within 1 % in f), how many it adds, the errors of
    damping and residue of those found, the fit error against the noise-free FRF, and how many
    residues have the sign no driving point can have (Im R >= 0)."""
    from workbench.identify.modal import Mode, fit_modes, synthesize

    f_hz = np.arange(0.0, 5001.0)
    band = (69.0, 3308.0)
    m = (f_hz >= band[0]) & (f_hz <= band[1])
    layout = [(295, 0.045, 0.3), (790, 0.10, 0.4), (1060, 0.033, 3.0), (1250, 0.055, 0.5), (1810, 0.017, 0.3), (1935, 0.03, 0.8), (2613, 0.02, 1.0), (2730, 0.03, 0.5)]

    def truth(rng, k):
        if k < seeds // 2:
            modes = layout
        else:
            modes = [(f, rng.uniform(0.005, 0.06), rng.uniform(0.3, 3.0)) for f in np.sort(rng.uniform(150, 3200, 6))]
        return [(f, z, -1j * c * 1e-7 * 2 * np.pi * f * z * np.exp(1j * rng.uniform(-0.3, 0.3))) for f, z, c in modes]

    def new(**kw):
        def run(f, h):
            fit = fit_modes(f, h, band_hz=band, **kw)
            return [md.pole for md in fit.modes], [md.residue for md in fit.modes], fit.lower_residual, fit.upper_residual
        return run

    variants = {
        "before: half the best column's orders, LSFD": lambda f, h: _old_rule(f, h, band),
        "stable in 6 of 30 orders + gain test, LSFD": new(refine_poles=False),
        "the same + refinement (fit_modes default)": new(),
        "the default with zeta_tol 5 %": new(zeta_tol=0.05),
    }
    print(f"\nthe choice of modes and the refinement on synthetic truth ({seeds} FRFs, band {band[0]:g}-{band[1]:g} Hz, "
          "noise as a share of the mean |h|; errors: median / 90th percentile):")
    for share in (0.03, 0.10, 0.20):
        print(f"  noise {share:.0%}")
        for name, run in variants.items():
            found = total = spurious = wrong_sign = 0
            zerr, rerr, ferr = [], [], []
            for k in range(seeds):
                rng = np.random.default_rng(100 + k)
                t = truth(rng, k)
                clean = synthesize(f_hz, [Mode.of_f_zeta(f, z).pole for f, z, _ in t], [r for *_, r in t])
                h = clean + share * np.mean(np.abs(clean)) * (rng.normal(size=f_hz.size) + 1j * rng.normal(size=f_hz.size)) / np.sqrt(2)
                poles, res, lr, ur = run(f_hz, h)
                got = [(Mode.of_pole(s), r) for s, r in zip(poles, res)]
                for f, z, r_true in t:
                    near = [g for g in got if abs(g[0].f_hz - f) <= 0.01 * f]
                    total += 1
                    if near:
                        g = min(near, key=lambda g: abs(g[0].f_hz - f))
                        found += 1
                        zerr.append(abs(g[0].damping_ratio - z) / z)
                        rerr.append(abs(g[1] - r_true) / abs(r_true))
                spurious += sum(not any(abs(g[0].f_hz - f) <= 0.01 * f for f, _, _ in t) for g in got)
                wrong_sign += sum(g[1].imag >= 0 for g in got)
                fitted = synthesize(f_hz[m], poles, res, lower_residual=lr, upper_residual=ur)
                ferr.append(np.linalg.norm(fitted - clean[m]) / np.linalg.norm(clean[m]))
            print(f"    {name:45s} found {found:2d} of {total}, spurious {spurious}, Im R >= 0: {wrong_sign} | "
                  f"zeta error {np.median(zerr):5.1%} / {np.percentile(zerr, 90):4.0%} | residue error {np.median(rerr):5.1%} / {np.percentile(rerr, 90):4.0%} | "
                  f"error vs noise-free {np.median(ferr):5.1%}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--order", type=int, default=30, help="highest LSCF order (modes) for ours and pyEMA (default 30, fit_modes' default)")
    ap.add_argument("--seeds", type=int, default=8, help="synthetic FRFs in the study of the choice of modes and the refinement (default 8)")
    args = ap.parse_args()
    pyEMA = load_pyema()

    from workbench.identify.impact import impact_frf, usable_band_hz

    ts = np.loadtxt(DATA / "impact_tool_tip_time_series.txt")
    rate_hz = (ts.shape[0] - 1) / float(ts[-1, 0] - ts[0, 0])
    t0 = time.perf_counter()
    frf = impact_frf(ts[:, 1], ts[:, 2], rate_hz=rate_hz, response_kind="acceleration", output="receptance")
    band = usable_band_hz(frf.f_hz, frf.snr_db)
    print(f"impact test: {ts.shape[0]} samples at {rate_hz:.1f} Hz; {frf.settings['hits_found']} hit "
          f"(peak {frf.hits[0].peak_n:.1f} N, {1e3 * frf.hits[0].duration_s:.2f} ms); receptance H1 in {time.perf_counter() - t0:.2f} s")
    print(f"usable band (response SNR >= 20 dB, first run): {band[0]:g}-{band[1]:g} Hz; pyEMA {getattr(pyEMA, '__version__', '?')}")

    tab = np.loadtxt(DATA / "frf_tool_tip_point1.txt")
    f_tab, h_tab = tab[:, 0], tab[:, 1] + 1j * tab[:, 2]
    # the impact FRF (1 Hz grid) against the table, in the band
    m = (frf.f_hz >= band[0]) & (frf.f_hz <= band[1])
    h_on_tab = np.interp(f_tab, frf.f_hz, frf.h.real) + 1j * np.interp(f_tab, frf.f_hz, frf.h.imag)
    mt = (f_tab >= band[0]) & (f_tab <= band[1])
    ratio = h_on_tab[mt] / h_tab[mt]
    rel = np.abs(h_on_tab[mt] - h_tab[mt]) / np.abs(h_tab[mt])
    print(f"impact FRF vs table in the band ({int(m.sum())} points): median |ratio| {np.median(np.abs(ratio)):.4f}, "
          f"median |phase| difference {np.median(np.abs(np.degrees(np.angle(ratio)))):.2f} deg, "
          f"relative difference median {np.median(rel):.1%} / 90th percentile {np.percentile(rel, 90):.1%}")

    total = passed = 0
    for name, (f, h) in {"FRF table": (f_tab, h_tab), "impact-test FRF": (frf.f_hz, frf.h)}.items():
        fit, ok = report(name, f, h, band, pyEMA, args.order)
        total += len(fit.modes)
        passed += ok
        if name == "FRF table":
            _table_total, _table_passed = len(fit.modes), ok
    print(f"\nall: {passed} of {total} modes within {F_TOL:.0%} / {ZETA_TOL:.0%} of pyEMA's LSCF")
    # the product as a user runs it: `workbench modal FILE` chooses the table's band by itself (the
    # 20 dB rule on the table's bin-to-bin noise; the impact test's band is the one above)
    from workbench.identify.impact import usable_band_hz as _band
    from workbench.identify.real_logs import table_snr_db

    own = _band(f_tab, table_snr_db(h_tab))
    print(f"\n`workbench modal {DATA.name}/frf_tool_tip_point1.txt` chooses the band {own[0]:g}-{own[1]:g} Hz by itself; on it:")
    fit, ok = report("FRF table, the product's own band", f_tab, h_tab, own, pyEMA, args.order)
    print(f"\nthe product's own answers: {ok + passed - _table_passed} of {len(fit.modes) + total - _table_total} modes within {F_TOL:.0%} / {ZETA_TOL:.0%} of pyEMA's LSCF (the table on its own band, the impact test on its)")
    synthetic_study(args.seeds)


if __name__ == "__main__":
    main()
