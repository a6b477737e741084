"""The report sections of the paper pipeline (``pipelines/paper.toml``): the summary against the
seed's figures, and the tolerance sweep with the kinematic bounds (pipeline steps; see
``pipelines/README.md``).

Every sentence of the summary is computed from the results it summarizes: a figure that differs
from the seed's is said to differ, with the reason where the results show one (e.g. the
conservative profile already meeting the tolerance at the full kinematic limits).
"""

from __future__ import annotations

import numpy as np

from workbench import seed as _seed
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param
from workbench.feedrate.settings import LOOP
from workbench.report.feedrate import COLORS, LABELS

#: the seed's figures (their home: :mod:`workbench.seed`)
SEED = {
    "sec31_im_reduction_pct": _seed.SEC31_IM_REDUCTION_PCT,
    "twin_reduction_pct": _seed.SEC33_TWIN_REDUCTION_PCT,
    "dt_faster_pct": _seed.SEC33_DT_FASTER_PCT,
    "compute_s_machining": _seed.SEC33_COMPUTE_S_MACHINING,
}
_T = _seed.SEC33_TWIN_REDUCTION_PCT


def _pct_agreement(ours: float, seed: float) -> str:
    """How a percentage of ours compares with the seed's, in words (within 5 points or 25 %: close)."""
    if not np.isfinite(ours):
        return "not measured"
    if abs(ours - seed) <= max(5.0, 0.25 * abs(seed)):
        return "reproduced (close)"
    if np.sign(ours) == np.sign(seed) and ours != 0:
        return "same direction, " + ("larger" if abs(ours) > abs(seed) else "smaller")
    return "**not reproduced**"


def _faster(cmp, m: str) -> float:
    base = cmp.metrics.get("conservative", {}).get("cycle_time_s")
    t = cmp.metrics.get(m, {}).get("cycle_time_s")
    return float("nan") if not base or t is None else 100.0 * (1.0 - t / base)


def _pred_cut(cmp, axis: str) -> float:
    """The DT-based run's RMS prediction error against the physics-based run's (closed loop, %)."""
    try:
        return 100.0 * (1.0 - cmp.metrics["dt"]["rms_prediction_error_mm"][axis] / cmp.metrics["physics"]["rms_prediction_error_mm"][axis])
    except KeyError:
        return float("nan")


def _meets(cmp, m: str) -> bool | None:
    d = cmp.metrics.get(m)
    return None if d is None else bool(d["tolerance_violation_samples"] == 0 and d.get("completed", True))


#: how far a closed-loop run's peak contour error moves under last-bit changes (measured, issue 23:
#: reference and soft machine, three variants each (BLAS threads, RLS block update): 8-11 µm on the
#: DT-based runs, 0-3 samples over); a verdict whose peak lies this close to the tolerance is marginal
def _spread_mm(cmp) -> float:
    """How much a run's largest contour error moves between runs that differ in their last bits
    (``LoopSettings.margin_guard`` of the tolerance, measured: benchmarks/results/bench_variation_comparisons*.txt)."""
    return float(cmp.settings.get("margin_guard", LOOP.margin_guard)) * cmp.tolerance_mm


def _marginal(cmp, m: str) -> bool:
    """Whether ``m``'s verdict on the tolerance rests on a margin smaller than the measured variation
    (either side of the tolerance: a run just over it may hold on another CPU, as one just under may not)."""
    d = cmp.metrics.get(m)
    return d is not None and abs(d["max_contour_error_mm"] - cmp.tolerance_mm) < _spread_mm(cmp)


def _verdict(cmp, m: str) -> str:
    """``meets`` / ``violates``, with ``(marginal)`` where the peak is within the measured spread (:func:`_spread_mm`) of the tolerance."""
    return ("meets" if _meets(cmp, m) else "violates") + (" (marginal)" if _marginal(cmp, m) else "")


def _yes(v: bool | None) -> str:
    return "-" if v is None else ("yes" if v else "no")


def _dt_faster_rows(sc: str, c) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3, scenario ``sc`` (comparison ``c``): the DT-based run's gain in cycle time over the conservative one (%), row and fact."""
    rows, facts = [], {}
    ours = _faster(c, "dt")
    seed = SEED["dt_faster_pct"][sc]
    d_dt, d_cons = c.metrics.get("dt", {}), c.metrics.get("conservative", {})
    rows.append((f"§3.3 {sc}: DT-based faster than conservative", f"{seed:g} %", f"{ours:.1f} % ({d_dt.get('cycle_time_s', float('nan')):.2f} s against {d_cons.get('cycle_time_s', float('nan')):.2f} s)", _pct_agreement(ours, seed)))
    facts[f"dt_faster_than_conservative_pct_{sc}"] = {"seed": seed, "ours": ours}
    return rows, facts


def _tolerance_rows(sc: str, c) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3, scenario ``sc``: whether each method keeps within the tolerance, against the seed's verdict."""
    rows, facts = [], {}
    for m, seed_meets in _seed.SEC33_MEETS_TOLERANCE.items():
        meets = _meets(c, m)
        d = c.metrics.get(m, {})
        detail = f"meets it, max {d.get('max_contour_error_mm', float('nan')) * 1e3:.0f} µm" if meets else f"violates it: {d.get('tolerance_violation_samples', 0)} samples over, max {d.get('max_contour_error_mm', float('nan')) * 1e3:.0f} µm"
        marginal = _marginal(c, m)
        if marginal:
            detail += f"; marginal: within {_spread_mm(c) * 1e3:.1f} µm of the tolerance, the peak's measured variation under last-bit changes"
        agreement = ("reproduced" if meets == seed_meets else "**not reproduced**") + (" (marginal)" if marginal else "")
        rows.append((f"§3.3 {sc}: {LABELS[m]} within the tolerance {c.tolerance_mm:g} mm", _yes(seed_meets), f"{_yes(meets)} ({detail})", agreement))
        facts[f"{m}_meets_tolerance_{sc}"] = {"seed": seed_meets, "ours": meets, "marginal": marginal}
    return rows, facts


def _oracle_rows(sc: str, c) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3, scenario ``sc``: the DT-based cycle time against the oracle's (none without an oracle or a DT-based run)."""
    rows, facts = [], {}
    d_dt = c.metrics.get("dt", {})
    if "oracle" in c.metrics and d_dt:
        d_o = c.metrics["oracle"]
        ratio = d_dt["cycle_time_s"] / d_o["cycle_time_s"]
        rows.append((f"§3.3 {sc}: DT-based cycle time against the oracle's (ours: the DT loop on the machine's true linear dynamics)", "-",
                     f"{ratio:.3f} ({d_dt['cycle_time_s']:.2f} s against {d_o['cycle_time_s']:.2f} s; the oracle {'meets' if _meets(c, 'oracle') else 'violates'} the tolerance)",
                     "goal ≤ 1.05 with the tolerance held: " + ("met" if ratio <= 1.05 and _meets(c, "dt") else ("**not met** (the DT-based run violates the tolerance)" if ratio <= 1.05 else "**not met**"))))  # fmt: skip
        facts[f"dt_over_oracle_{sc}"] = {"ours": ratio, "goal": 1.05, "oracle_meets": _meets(c, "oracle")}
    return rows, facts


def _second_comparison_rows(sc: str, identified, seed_margin) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3, scenario ``sc``: the DT-based run of the second comparisons (``identified``: with the
    identified Ĝ, ``seed_margin``: at the seed's fixed margin; each None if not run)."""
    rows = []
    for label, other in (("the identified Ĝ (static gain 1)", identified), ("the seed's fixed margin (E_max 0.8 × tolerance) and n2 = 2", seed_margin)):
        if other is None or "dt" not in other.metrics:
            continue
        d = other.metrics["dt"]
        rows.append((f"§3.3 {sc}, with {label}: DT-based", "meets the tolerance",
                     f"{d['cycle_time_s']:.2f} s, max {d['max_contour_error_mm'] * 1e3:.0f} µm, {d['tolerance_violation_samples']} samples over" + ("" if d.get("completed", True) else " (stopped)"),
                     "second comparison (see its section)"))  # fmt: skip
    return rows, {}


def _twin_rows(cmps: dict, twin) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3: the twin's cut of the prediction error, closed loop (``cmps``: scenario -> comparison)
    and on the recorded logs (``twin``: its evaluations)."""
    rows, facts = [], {}
    logs = {(e.axis, e.scenario): e for e in twin}
    for (axis, sc), seed in SEED["twin_reduction_pct"].items():
        ours = _pred_cut(cmps[sc], axis)
        pm = cmps[sc].metrics
        rows.append(
            (f"§3.3 {sc}, {axis}: twin's cut of the prediction error (closed loop, DT-based run against physics-based run)", f"{seed:g} %",
             f"{ours:.1f} % ({pm['physics']['rms_prediction_error_mm'][axis] * 1e3:.1f} → {pm['dt']['rms_prediction_error_mm'][axis] * 1e3:.1f} µm RMS)", _pct_agreement(ours, seed))
        )  # fmt: skip
        facts[f"twin_cut_closed_loop_pct_{axis}_{sc}"] = {"seed": seed, "ours": ours}
        e = logs.get((axis, sc))
        if e is not None:
            ours_log = 100.0 * (1 - e.rms_hybrid_im_mm / e.rms_physics_mm)  # hybrid (+ IM where it has one) against physics only
            rows.append(
                (f"§3.3 {sc}, {axis}: the same on the recorded log (hybrid{' + IM' if e.omegas else ''} against physics only)", f"{seed:g} %",
                 f"{ours_log:.1f} % ({e.rms_physics_mm * 1e3:.0f} → {e.rms_hybrid_im_mm * 1e3:.1f} µm RMS)", _pct_agreement(ours_log, seed))
            )  # fmt: skip
            facts[f"twin_cut_log_pct_{axis}_{sc}"] = {"seed": seed, "ours": ours_log}
    return rows, facts


def _compute_rows(machining) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3: the DT-based machining run's compute time against the seed's (none without that run)."""
    rows, facts = [], {}
    dtm = machining.metrics.get("dt", {})
    if dtm:
        rows.append(
            ("§3.3 machining: compute for the whole trajectory (DT-based)", f"{SEED['compute_s_machining']:g} s",
             f"{dtm['compute_time_s']:.2f} s for a {dtm['motion_time_s']:.2f} s run (the {dtm['cycle_time_s']:.2f} s cycle and the settling after it; LP median {dtm['lp_solve_ms']['median']:.1f} ms)",
             f"{dtm['compute_time_s'] / SEED['compute_s_machining']:.2f} × the seed's (a timing of this run: it moves with the machine and its load; the seed's ran on a dSPACE board)"),
        )  # fmt: skip
        facts["compute_s_machining"] = {"seed": SEED["compute_s_machining"], "ours": dtm["compute_time_s"]}
    return rows, facts


def _sec31_rows(sec31, sec31_si) -> tuple[list[tuple[str, ...]], dict]:
    """§3.1: the internal model's cut of the prediction error (%), with the product's feature unit and the seed's SI."""
    rows, facts = [], {}
    if sec31 is not None:
        ours = sec31.reduction_pct
        rows.append(("§3.1: the internal model's cut of the RMS prediction error (Fig. 4)", f"{SEED['sec31_im_reduction_pct']:g} %",
                     f"{ours:.1f} % ({sec31.rms_without_im_mm * 1e3:.1f} → {sec31.rms_with_im_mm * 1e3:.1f} µm)", _pct_agreement(ours, SEED["sec31_im_reduction_pct"])))  # fmt: skip
        facts["sec31_im_reduction_pct"] = {"seed": SEED["sec31_im_reduction_pct"], "ours": ours}
    if sec31_si is not None:
        ours = sec31_si.reduction_pct
        rows.append(("§3.1 with the twin's features in m (the seed's SI)", f"{SEED['sec31_im_reduction_pct']:g} %",
                     f"{ours:.1f} % ({sec31_si.rms_without_im_mm * 1e3:.1f} → {sec31_si.rms_with_im_mm * 1e3:.1f} µm)", _pct_agreement(ours, SEED["sec31_im_reduction_pct"])))  # fmt: skip
        facts["sec31_si_im_reduction_pct"] = {"seed": SEED["sec31_im_reduction_pct"], "ours": ours}
    return rows, facts


def _identification_rows(models, references) -> tuple[list[tuple[str, ...]], dict]:
    """§3.2: each identified Ĝ against Eq. 16 (RMS relative difference over its coherent band)."""
    from workbench.report.identification import vs_reference

    rows, facts = [], {}
    ref_of = {r.axis: r for r in references}
    for m in models:
        rms, mx, h1 = vs_reference(m, ref_of.get(m.axis))
        if rms is None:
            continue
        rows.append((f"§3.2 axis {m.axis}: identified Ĝ against Eq. 16 (RMS relative difference over the coherent band)", "Eq. 16 (identified on the seed's machine)",
                     f"{100 * rms:.1f} % (the measured H1 itself: {100 * h1:.1f} %; the fit against H1: {100 * m.rel_err_rms:.1f} %)",
                     "the model follows our machine, which is Eq. 16 with an unmodeled structural mode, lag and friction" if h1 > 0.05 else "reproduced (close)"))  # fmt: skip
        facts[f"identified_vs_eq16_rms_{m.axis}"] = {"ours": rms, "h1_vs_eq16_rms": h1, "fit_vs_h1_rms": m.rel_err_rms}
    return rows, facts


def _free_gain_rows(free_gain_loop, gains: dict) -> tuple[list[tuple[str, ...]], dict]:
    """§3.3 air: the loop with the identified Ĝ, static gain left free (``gains``: axis -> its Ĝ(1))."""
    rows, facts = [], {}
    if free_gain_loop is not None:
        for meth in ("physics", "dt"):
            d = free_gain_loop.metrics.get(meth)
            if d is None:
                continue
            ours = f"max contour error {d['max_contour_error_mm']:.3g} mm" + ("" if d.get("completed", True) else f"; {d['message']}")
            rows.append((f"§3.3 air, the identified Ĝ with its static gain left free: {LABELS[meth]}", "(the seed's identified Ĝ serves in its loop)", ours,
                         "a free static gain cannot serve in the loop; held at 1 it does (the rows above)"))  # fmt: skip
            facts[f"free_gain_loop_{meth}"] = {"max_contour_error_mm": d["max_contour_error_mm"], "completed": d.get("completed", True), "static_gain": gains}
    return rows, facts


def _which_g_paragraph(cmps: dict) -> str:
    """The paragraph on which Ĝ the headline comparisons use, and what the oracle is."""
    return (
        "**Which Ĝ.** The headline comparisons use the seed's physics model, Eq. 16, as Ĝ: in the seed Ĝ *is* Eq. 16 and the machine departs "
        "from it, as the reference machine (v2) does with its structural modes (x at 12 Hz), lags and friction. The identified Ĝ (static gain held at 1) "
        "is the second comparison, in its own sections. The **oracle** is ours, not the seed's: the DT-based loop whose servo prediction goes through the "
        "machine's true linear dynamics (same C, same data-driven part on top), meant as what a perfect physics model gives with this pre-compensation; "
        "its twin and adaptive margin are its own, so it is no strict ceiling"
        + (f" (here it is slower than the DT-based run in {' and '.join(slower)})" if (slower := [sc for sc, c in cmps.items() if "oracle" in c.metrics and "dt" in c.metrics and c.metrics["oracle"]["cycle_time_s"] > c.metrics["dt"]["cycle_time_s"]]) else "")
        + "."
    )


def _scenario_paragraph(sc: str, c, sm, bound) -> str | None:
    """The paragraph of scenario ``sc`` (comparison ``c``; ``sm``: the one at the seed's fixed margin,
    or None; ``bound``: the time-optimal bound, or None); None without its three methods' runs."""
    cons = c.metrics.get("conservative", {})
    dt = c.metrics.get("dt", {})
    phys = c.metrics.get("physics", {})
    if not (cons and dt and phys):
        return None
    s = (f"**{sc.capitalize()}**: the DT-based run takes {dt['cycle_time_s']:.2f} s, the physics-based {phys['cycle_time_s']:.2f} s and the conservative "
         f"{cons['cycle_time_s']:.2f} s (its limits' scale {cons.get('scale', float('nan')):.3g}); DT-based is {abs(_faster(c, 'dt')):.1f} % "
         f"{'faster' if _faster(c, 'dt') >= 0 else 'slower'} than conservative (seed: {SEED['dt_faster_pct'][sc]:g} % faster). ")  # fmt: skip
    s += "The DT-based run " + ("stays within" if _meets(c, "dt") else "**exceeds**") + f" the {c.tolerance_mm:g} mm tolerance (max {dt['max_contour_error_mm'] * 1e3:.0f} µm); "
    s += "the physics-based run " + ("also stays within it" if _meets(c, "physics") else "exceeds it") + f" (max {phys['max_contour_error_mm'] * 1e3:.0f} µm; seed: it violates it)."
    orc = c.metrics.get("oracle")
    if orc:
        s += (f" The oracle takes {orc['cycle_time_s']:.2f} s and " + ("meets" if _meets(c, "oracle") else "**exceeds**") + " the tolerance"
              f" (max {orc['max_contour_error_mm'] * 1e3:.0f} µm): the DT-based run takes {dt['cycle_time_s'] / orc['cycle_time_s']:.3f} × its time (goal ≤ 1.05).")  # fmt: skip
    lags = (c.runs.get("dt").extra.get("twin_lags") or {}) if c.runs.get("dt") is not None else {}
    if lags:
        s += " The twin's n2 (past x̂ steps), chosen per axis on the pre-training cycle: " + ", ".join(f"{a} {v['n2']}" for a, v in sorted(lags.items())) + "."
    if dt["cycle_time_s"] > phys["cycle_time_s"] * 1.01:
        s += (f" The DT-based run is slower than the physics-based one: its prediction, closer to the measured error, reaches E_max "
              f"where Ĥ's does not ({dt.get('contour_limit_exceeded_windows', 0)} windows whose plan exceeds the window's limit in prediction, against "
              f"{phys.get('contour_limit_exceeded_windows', 0)}: where the past committed the excess, or where it was worth its price up to the tolerance), and the LP slows down there.")  # fmt: skip
    if sm is not None and "dt" in sm.metrics:
        d = sm.metrics["dt"]
        s += (f" At the seed's fixed margin (E_max {sm.limits.e_max_mm:g} mm) with n2 = {sm.settings['n2']}, the DT-based run takes {d['cycle_time_s']:.2f} s and "
              + ("meets the tolerance" if _meets(sm, "dt") else f"**exceeds** the tolerance on {d['tolerance_violation_samples']} samples (max {d['max_contour_error_mm'] * 1e3:.0f} µm): "
                 f"{sm.settings['n2']} past x̂ steps cannot carry the structural mode's response over the LP's horizon, and a fixed {(sm.tolerance_mm - sm.limits.e_max_mm) * 1e3:.0f} µm margin "
                 f"is less than the twin's misses") + ".")  # fmt: skip
    if cons.get("scale") == 1.0 and cons.get("meets_tolerance"):
        s += (" **Why the seed's gain does not appear:** on this machine the conservative profile meets the tolerance at the full kinematic limits "
              "(no scaling down is needed), so the kinematic limits, not the tolerance, set every method's cycle time")  # fmt: skip
        if bound is not None:
            s += f": the time-optimal bound on the path and limits is {bound.time_s:.2f} s, {100 * (1 - bound.time_s / cons['cycle_time_s']):.1f} % under the conservative run"
        s += "."
    return s


def _twin_prediction_paragraph(air, machining) -> str:
    """The paragraph on the twin's cut of the prediction error, closed loop, against the seed's."""
    cut_air = [_pred_cut(air, a) for a in "xy"]
    cut_mach = [_pred_cut(machining, a) for a in "xy"]
    return (
        f"**The twin's prediction**: closed loop, the twin cuts the RMS prediction error of the physics model by {cut_air[0]:.0f} % / {cut_air[1]:.0f} % (x / y, air) and "
        f"{cut_mach[0]:.0f} % / {cut_mach[1]:.0f} % (machining); the seed reports {_T['x', 'air']:.1f} % / {_T['y', 'air']:.1f} % and {_T['x', 'machining']:.1f} % / {_T['y', 'machining']:.1f} %. The physics model Ĥ = Ĝ·C "
        f"misses the reference machine by {air.metrics['physics']['rms_prediction_error_mm']['x'] * 1e3:.0f} / {air.metrics['physics']['rms_prediction_error_mm']['y'] * 1e3:.0f} µm RMS (air; friction, "
        "the lag and what the fit leaves out), which the data-driven model learns."
    )  # fmt: skip


def _free_gain_paragraph(free_gain_loop, gains: dict, idair, air) -> str | None:
    """The paragraph on Ĝ in the loop: its static gain left free (``gains``: axis -> Ĝ(1)) and held at 1
    (``idair``: the air comparison with the identified Ĝ); None without those runs."""
    if not (free_gain_loop is not None and gains and "physics" in free_gain_loop.metrics and idair is not None):
        return None
    d = free_gain_loop.metrics["physics"]
    eq16 = air
    s = (f"**Ĝ in the loop: the identified models, their static gain held at 1.** Left free, the fit gives Ĝ(1) = "
         f"{', '.join(f'{g:.3f} ({a})' for a, g in sorted(gains.items()))} where the machine's position loops have 1 (the swept-sine test "
         "measures acceleration from 2 Hz up, which does not fix the static gain), and the pre-compensation C inverts Ĝ: a few per cent of gain "
         f"become millimetres of position error on the butterfly (the physics-based run's contour error reaches {d['max_contour_error_mm']:.2g} mm"
         + ("" if "dt" not in free_gain_loop.metrics else ("; the DT-based run " + ("completes" if free_gain_loop.metrics["dt"].get("completed", True) else "is stopped by the contour limit")))
         + "). Held at 1 (the integral action), the identified models follow the machine: the physics-based run's RMS prediction error is "
         f"{idair.metrics['physics']['rms_prediction_error_mm']['x'] * 1e3:.0f} / {idair.metrics['physics']['rms_prediction_error_mm']['y'] * 1e3:.0f} µm (x / y, air)")  # fmt: skip
    s += f", against {eq16.metrics['physics']['rms_prediction_error_mm']['x'] * 1e3:.0f} / {eq16.metrics['physics']['rms_prediction_error_mm']['y'] * 1e3:.0f} µm with Eq. 16 as Ĝ (the headline comparison)"
    return s + "."


def _identified_paragraph(ident: dict, gains: dict, free_gain_loop) -> str | None:
    """The paragraph on the second comparison, with the identified Ĝ (``ident``: scenario -> comparison); None without one."""
    if not ident:
        return None
    parts = []
    for sc, c in sorted(ident.items()):
        ph, dt = c.metrics.get("physics", {}), c.metrics.get("dt", {})
        if ph and dt:
            parts.append(f"{sc}: physics-based max {ph['max_contour_error_mm']:.2g} mm (RMS prediction error {ph['rms_prediction_error_mm']['x'] * 1e3:.0f} / {ph['rms_prediction_error_mm']['y'] * 1e3:.0f} µm, x / y), "
                         f"DT-based {dt['cycle_time_s']:.2f} s, max {dt['max_contour_error_mm'] * 1e3:.0f} µm" + ("" if dt.get("completed", True) else f" ({dt['message']})"))  # fmt: skip
    if parts:
        s = ("**With the identified Ĝ** (static gain held at 1; the second comparison): " + "; ".join(parts)
             + ". The swept-sine test on the full machine fits x's 12 Hz mode but also a spurious, nearly undamped pole pair, and its band stops where friction takes over: as a physics model it is worse than Eq. 16 here (identification on a machine with friction: issue 20).")  # fmt: skip
        if gains and free_gain_loop is None:
            s += " Left free, the fit's static gain is " + ", ".join(f"{g:.3f} ({a})" for a, g in sorted(gains.items())) + " where the machine's position loops have 1."
        return s
    return None


def _sec31_paragraph(sec31) -> str:
    """The paragraph on §3.1: the internal model's change of the prediction error, reproduced or not."""
    return (
        f"**§3.1**: with the seed's settings the internal model changes the RMS prediction error by {-sec31.reduction_pct:+.1f} % (seed: -{_seed.SEC31_IM_REDUCTION_PCT:g} %): "
        + ("reproduced." if _pct_agreement(sec31.reduction_pct, _seed.SEC31_IM_REDUCTION_PCT).startswith("reproduced") else
           "not reproduced. The seed leaves the trajectory of Fig. 3, the features' units and the noise open; the §3.1 section's sensitivity table shows how the figure moves with them.")  # fmt: skip
    )


def _compute_paragraph(dtm: dict) -> str:
    """The paragraph on the DT-based machining run's compute (``dtm``: its metrics)."""
    return (
        f"**Compute**: the DT-based machining run took {dtm['compute_time_s']:.1f} s of computation for a {dtm['motion_time_s']:.1f} s run (its {dtm['cycle_time_s']:.2f} s cycle and the settling after it) "
        f"(seed: {_seed.SEC33_COMPUTE_S_MACHINING:g} s for the whole trajectory); the LP's median solve is {dtm['lp_solve_ms']['median']:.1f} ms per window"
        + (f", and its slowest window took {dtm['window_compute_ms']['max']:.0f} ms of compute for {dtm['window_compute_ms']['window_ms']:.0f} ms of motion "
           f"({'none' if not dtm['window_compute_ms']['over_window'] else dtm['window_compute_ms']['over_window']} of its windows longer than their motion)." if dtm.get("window_compute_ms") else ".")
    )


def _sweep_paragraph(sweep, kinematic, bound) -> str:
    """The paragraph beyond the seed: the tolerance sweep (air), with the kinematic optimum and the time-optimal bound."""
    pts = _sweep_points(sweep)
    both = [p for p in pts if p["dt_meets"] and not p["physics_meets"]]
    firm = [p for p in both if not (p.get("dt_marginal") or p.get("physics_marginal"))]

    def tag(p, m):
        return ("meets" if p[f"{m}_meets"] else "violates") + (", marginal" if p.get(f"{m}_marginal") else "")

    return (
        "**Beyond the seed** (air, the tolerance swept with E_max at 80 % of it): "
        + (f"at {', '.join(format(p['tolerance_mm'], 'g') for p in both)} mm the seed's pattern appears (physics-based violates the tolerance, DT-based meets it"
           + ("" if len(firm) == len(both) else f"; marginal at {', '.join(format(p['tolerance_mm'], 'g') for p in both if p not in firm)} mm: a peak within {100 * LOOP.margin_guard:g} % of its tolerance, the variation last-bit changes give") + "); "
           if both else "no tolerance shows the seed's pattern (physics-based violating, DT-based meeting); ")
        + "; ".join(f"{p['tolerance_mm']:g} mm: DT {p['dt_s']:.2f} s ({tag(p, 'dt')}), physics {p['physics_s']:.2f} s ({tag(p, 'physics')})" for p in pts)
        + (f". Kinematic optimum of the LP (no contour limit) {kinematic.metrics['physics']['cycle_time_s']:.2f} s" if kinematic is not None else "")
        + (f"; time-optimal bound {bound.time_s:.2f} s." if bound is not None else ".")
    )  # fmt: skip


def _figures_table(rows):
    """The table of the seed's figures beside ours (``rows``: figure, seed, ours, agreement)."""
    from workbench.report.section import Table

    return Table(("the seed's figure", "seed", "ours (simulated reference machine)", "agreement"), tuple(rows), caption="The seed's figures beside ours, as measured by this run")


def _agreement_text():
    """What the table's agreement words mean, and where the machine comes from."""
    from workbench.report.section import Text

    return Text("Agreement: *reproduced (close)* within 5 points or 25 % of the seed's figure; *same direction* when the sign agrees but not the size. "
                "The machine is simulated (datasets/machines/reference_machine.toml: Eq. 16 with an unmodeled structural mode, a load-angle lag, friction, "
                "cutting forces at the spindle harmonics, 1 µm encoders); the seed's figures come from its desktop CNC.")  # fmt: skip


@step(
    produces="section",
    inputs={
        "air": Input("feedrate_comparison", "the air-cutting comparison at the seed's settings"),
        "machining": Input("feedrate_comparison", "the machining comparison at the seed's settings"),
        "sec31": Input("prediction_study", "the §3.1 study at the seed's settings", optional=True),
        "twin": Input("twin_evaluation", "the twin on recorded runs (axis, scenario)", many=True, optional=True),
        "models": Input("axis_model", "the identified Ĝx, Ĝy", many=True, optional=True),
        "references": Input("transfer_function", "Eq. 16 per axis (matched by axis)", many=True, optional=True),
        "sweep": Input("feedrate_comparison", "the tolerance sweep", many=True, optional=True),
        "kinematic": Input("feedrate_comparison", "the LP without a contour limit", optional=True),
        "bound": Input("time_optimal_bound", "the time-optimal bound on the path", optional=True),
        "free_gain_loop": Input("feedrate_comparison", "the comparison with the identified Ĝ, static gain left free, in the loop", optional=True),
        "free_models": Input("axis_model", "the identified Ĝx, Ĝy with their static gain left free", many=True, optional=True),
        "identified": Input("feedrate_comparison", "the comparisons with the identified Ĝ (static gain 1), air and machining (matched by scenario)", many=True, optional=True),
        "seed_margin": Input("feedrate_comparison", "the comparisons at the seed's fixed margin and n2 = 2 (matched by scenario)", many=True, optional=True),
        "sec31_si": Input("prediction_study", "the §3.1 study with the twin's features in m (the seed's SI)", optional=True),
        "twin_si": Input("twin_evaluation", "the twin on recorded runs with its features in m", many=True, optional=True),
        "loop_si": Input("feedrate_comparison", "the DT-based comparisons with the twin's features in m (matched by scenario)", many=True, optional=True),
        "chain": Input("feedrate_comparison", "the analyst's chain: every method planned with Ĝ identified from the machine's own feed-chirp test, air and machining (matched by scenario); its figures lead the summary", many=True, optional=True),
        "chain_models": Input("axis_model", "the Ĝx, Ĝy the analyst's chain planned with", many=True, optional=True),
    },
    params={"title": Param("str", "the section's title", default="Summary: what was reproduced, what was not, and why")},
)
def paper_summary(air, machining, sec31=None, twin=(), models=(), references=(), sweep=(), kinematic=None, bound=None, free_gain_loop=None, free_models=(), identified=(), seed_margin=(), sec31_si=None, twin_si=(), loop_si=(), chain=(), chain_models=(), *, title):
    """The plain-language summary and the table of the seed's figures beside ours (placed first in the report)."""
    from workbench.report.section import Section, Text

    cmps = {"air": air, "machining": machining}
    ident = {c.scenario: c for c in identified}
    seedm = {c.scenario: c for c in seed_margin}
    gains = {m.axis: float(np.sum(m.num) / np.sum(m.den)) for m in free_models}
    dtm = machining.metrics.get("dt", {})
    row_groups = []
    for sc, c in cmps.items():
        row_groups += [_dt_faster_rows(sc, c), _tolerance_rows(sc, c), _oracle_rows(sc, c), _second_comparison_rows(sc, ident.get(sc), seedm.get(sc))]
    row_groups += [_twin_rows(cmps, twin), _compute_rows(machining), _sec31_rows(sec31, sec31_si), _identification_rows(models, references), _free_gain_rows(free_gain_loop, gains)]
    rows, facts = [], {}
    for group_rows, group_facts in row_groups:
        rows += group_rows
        facts.update(group_facts)

    said = [_which_g_paragraph(cmps)]
    said += [_scenario_paragraph(sc, c, seedm.get(sc), bound) for sc, c in cmps.items()]
    said += [_twin_prediction_paragraph(air, machining), _free_gain_paragraph(free_gain_loop, gains, ident.get("air"), air), _identified_paragraph(ident, gains, free_gain_loop)]
    said += [_sec31_paragraph(sec31) if sec31 is not None else None, _feature_unit_paragraph(cmps, sec31, sec31_si, twin, twin_si, loop_si)]
    said += [_compute_paragraph(dtm) if dtm else None, _sweep_paragraph(sweep, kinematic, bound) if sweep else None]
    said = [s for s in said if s]
    if chain:
        said.insert(0, _chain_headline({c.scenario: c for c in chain}, cmps, chain_models))
    blocks = (Text("\n\n".join(said)), _figures_table(rows), _agreement_text())
    return Section(title=title, blocks=blocks, metrics={"seed_vs_ours": facts})


def _chain_headline(chain: dict, seed_chain: dict, models) -> str:
    """The summary's first paragraph (issue 37): which chain a user should run and why, with the
    figures of both. ``chain``: scenario -> the comparison planned with Ĝ from the machine's own
    feed-chirp test; ``seed_chain``: scenario -> the comparison with Eq. 16 as Ĝ (the seed's)."""

    def fig(c, m):
        d = c.metrics.get(m)
        if d is None:
            return None
        return f"{d['cycle_time_s']:.2f} s, {d['tolerance_violation_samples']} over, {1e3 * d['max_contour_error_mm']:.0f} µm" + (f" (scale {d['scale']:.3g})" if m == "conservative" and d.get("scale") is not None else "")

    parts = []
    for sc, c in chain.items():
        figs = "; ".join(f"{LABELS[m]} {f}" for m in ("conservative", "physics", "dt", "oracle") if (f := fig(c, m)))
        seed = seed_chain.get(sc)
        cons, dt = (seed.metrics.get("conservative"), seed.metrics.get("dt")) if seed is not None else (None, None)
        gain = f"; with Eq. 16 as Ĝ (the seed's chain, below) DT-based {100 * (1 - dt['cycle_time_s'] / cons['cycle_time_s']):.1f} % faster than conservative ({dt['cycle_time_s']:.2f} s against {cons['cycle_time_s']:.2f} s)" if cons and dt else ""
        parts.append(f"{sc}: {figs}{gain}")
    orders = ", ".join(f"{m.axis} {m.orders[0]},{m.orders[1]}" for m in models)
    tol = next(iter(chain.values())).tolerance_mm
    held = all(c.metrics.get("physics", {}).get("tolerance_violation_samples", 1) == 0 for c in chain.values())
    return (
        f"**Run the analyst's chain.** Identify the machine first (its own feed-chirp test: the chirp riding on a constant feed; Ĝx, Ĝy{f' at orders {orders}' if orders else ''}), "
        f"then plan every method with those models. On the reference machine at the seed's settings (tolerance {tol:g} mm): " + "; ".join(parts) + ". "
        + ("With a good model every method runs at the kinematic limits within the tolerance, the physics-based plan included: the seed's contest does not happen at 0.15 mm. "
           if held else "")
        + "The seed's chain (Eq. 16, which does not know the 12 Hz mode, as Ĝ) reproduces the seed's figures below, but it hands every method a poor model: it is the reproduction, not the product's result. "
        "Where the twin can earn its place (tighter tolerances, the cutting forces, a machine that has changed since it was measured): `workbench sweep pipelines/sweeps/contest.toml`, "
        "`workbench run pipelines/changed_machine.toml` (README, \"The analyst's chain\")."
    )


def _run_in_words(x: dict) -> str:
    """A run's cycle and samples over the tolerance, or where it stopped."""
    over = x["tolerance_violation_samples"]
    return (f"{x['cycle_time_s']:.2f} s, {over} sample{'s' if over != 1 else ''} over" if x.get("completed", True)
            else f"stopped after {x['cycle_time_s']:.2f} s ({over} over)")  # fmt: skip


def _feature_unit_paragraph(cmps, sec31, sec31_si, twin, twin_si, loop_si) -> str:
    """The twin's feature unit, mm (the product's) against m (the seed's SI), in §3.1, on the
    recorded runs and in the closed loop, and why the product keeps its default ("" without SI runs)."""
    if sec31_si is None and not twin_si and not loop_si:
        return ""
    parts = []
    if sec31_si is not None and sec31 is not None:
        parts.append(
            f"in §3.1 the internal model changes the RMS prediction error by {-sec31_si.reduction_pct:+.1f} % in m (seed -{_seed.SEC31_IM_REDUCTION_PCT:g} %) against "
            f"{-sec31.reduction_pct:+.1f} % in mm, but the hybrid model with it predicts to {sec31_si.rms_with_im_mm * 1e3:.0f} µm RMS in m against "
            f"{sec31.rms_with_im_mm * 1e3:.0f} µm in mm (physics alone {sec31.rms_physics_mm * 1e3:.0f} µm)"
        )
    mm_of = {(e.axis, e.scenario): e for e in twin}
    pairs = [(e, mm_of.get((e.axis, e.scenario))) for e in twin_si]
    pairs = [(si, mm) for si, mm in pairs if mm is not None]
    if pairs:
        parts.append(
            "on the recorded runs the hybrid model (with its internal model where it has one) predicts to "
            + ", ".join(f"{si.rms_hybrid_im_mm * 1e3:.0f} µm in m against {mm.rms_hybrid_im_mm * 1e3:.0f} µm in mm ({si.axis}, {si.scenario}; physics alone {si.rms_physics_mm * 1e3:.0f})" for si, mm in pairs)
        )
    loop, mm_better = [], True
    for c in loop_si:
        d, ref = c.metrics.get("dt"), cmps.get(c.scenario)
        if d is None or ref is None or "dt" not in ref.metrics:
            continue
        r = ref.metrics["dt"]
        loop.append(f"{c.scenario}: {_run_in_words(d)} in m against {_run_in_words(r)} in mm")
        mm_better = mm_better and (r.get("completed", True) or not d.get("completed", True)) and (not d.get("completed", True) or (
            r["tolerance_violation_samples"] <= d["tolerance_violation_samples"] and r["cycle_time_s"] <= d["cycle_time_s"]))
    if loop:
        parts.append("in the closed loop (DT-based) " + "; ".join(loop))
    return (
        "**The twin's feature unit** (the length unit of its regression; the API is in mm either way): "
        + "; ".join(parts)
        + ". In m the ridge λ and the bias column hold the position features back far harder (the §3.1 section's figure against λ), so the internal "
        "model's share grows while the prediction as a whole gets worse; "
        + ("the product keeps mm, chosen on the closed-loop evidence above (in mm every DT-based run completes at least as fast with at most as many "
           "samples over the tolerance), and the m rows are the seed's reproduction setting." if loop and mm_better else
           "the product keeps mm; **this run's closed loops do not all favour it** (see above).")
    )


SWEEP_METHODS = ("conservative", "physics", "dt", "oracle")


def _sweep_points(sweep) -> list[dict]:
    pts = []
    for c in sorted(sweep, key=lambda c: c.tolerance_mm):
        p = {"tolerance_mm": c.tolerance_mm, "e_max_mm": c.limits.e_max_mm}
        for m in SWEEP_METHODS:
            d = c.metrics.get(m)
            if d is None:
                continue
            p[f"{m}_s"] = d["cycle_time_s"]
            p[f"{m}_meets"] = _meets(c, m)
            p[f"{m}_marginal"] = _marginal(c, m)
            p[f"{m}_max_contour_mm"] = d["max_contour_error_mm"]
            p[f"{m}_samples_over"] = d["tolerance_violation_samples"]
            p[f"{m}_completed"] = d.get("completed", True)
        pts.append(p)
    return pts


def _sweep_figure(pts, kinematic, bound, reference):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_e) = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    tol = np.array([p["tolerance_mm"] for p in pts])
    for m in SWEEP_METHODS:
        if not all(f"{m}_s" in p for p in pts):
            continue
        t = np.array([p[f"{m}_s"] for p in pts])
        ok = np.array([bool(p[f"{m}_meets"]) for p in pts])
        ax_t.plot(tol, t, "-", color=COLORS[m], lw=1.0, label=f"{LABELS[m]} (filled: meets the tolerance)")
        ax_t.plot(tol[ok], t[ok], "o", color=COLORS[m])
        ax_t.plot(tol[~ok], t[~ok], "o", mfc="white", color=COLORS[m])
        e = np.array([p[f"{m}_max_contour_mm"] for p in pts])
        ax_e.plot(tol, e * 1e3, "o-", color=COLORS[m], lw=1.0, label=LABELS[m])
    if kinematic is not None:
        ax_t.axhline(kinematic.metrics["physics"]["cycle_time_s"], color="k", ls="--", lw=0.8, label="kinematic optimum of the LP (no contour limit)")
    if bound is not None:
        ax_t.axhline(bound.time_s, color="k", ls=":", lw=0.8, label="time-optimal bound (path and limits)")
    if reference is not None and "conservative" in reference.metrics:
        d = reference.metrics["conservative"]
        ax_t.plot([reference.tolerance_mm], [d["cycle_time_s"]], "s", color=COLORS["conservative"], label=f"conservative at {reference.tolerance_mm:g} mm")
    ax_e.plot(tol, tol * 1e3, color="k", ls="--", lw=0.8, label="the tolerance")
    ax_t.set_xlabel("contour tolerance (mm); physics-based E_max = 0.8 × tolerance, DT and oracle: the adaptive margin")
    ax_t.set_ylabel("cycle time (s)")
    ax_e.set_xlabel("contour tolerance (mm)")
    ax_e.set_ylabel("max measured contour error (µm)")
    for ax in (ax_t, ax_e):
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=7)
    return fig


@step(
    produces="section",
    inputs={
        "comparisons": Input("feedrate_comparison", "the comparisons of the sweep (one per tolerance)", many=True),
        "kinematic": Input("feedrate_comparison", "the LP without a contour limit (physics-based)", optional=True),
        "bound": Input("time_optimal_bound", "the time-optimal bound on the path", optional=True),
        "reference": Input("feedrate_comparison", "the comparison at the seed's settings (its conservative run is drawn)", optional=True),
    },
    params={"title": Param("str", "the section's title", default="Beyond the seed: cycle time against the tolerance, and the kinematic bounds")},
)
def tolerance_sweep_section(comparisons, kinematic=None, bound=None, reference=None, *, title):
    """Cycle time and max contour error against the tolerance for the physics- and DT-based methods, with the kinematic optimum and the time-optimal bound."""
    from workbench.report.section import Section, Table, Text, svg_figure

    pts = _sweep_points(comparisons)
    rows = []
    shown = [m for m in SWEEP_METHODS if any(f"{m}_s" in p for p in pts)]
    for p in pts:
        row = [f"{p['tolerance_mm']:g}", f"{p['e_max_mm']:g}"]
        for m in shown:
            if f"{m}_s" in p:
                flag = "" if p[f"{m}_completed"] else " (stopped)"
                row += [f"{p[f'{m}_s']:.2f}{flag}", f"{p[f'{m}_max_contour_mm'] * 1e3:.0f}", str(p[f"{m}_samples_over"])]
            else:
                row += ["-", "-", "-"]
        rows.append(tuple(row))
    models = comparisons[0].settings.get("models", "") if comparisons else ""
    text = ("The tolerance swept on the air-cutting butterfly with E_max at 80 % of it (the seed's 25 % safety factor), every other setting the seed's"
            + (f"; Ĝ: {models}" if models else "") + ". "
            "The floor: the LP without a contour limit (the kinematic optimum of the windowed LP, with its rest-to-rest horizons and sampled time), "
            "and the time-optimal bound on the same path and limits (feed and per-axis acceleration only, continuous time: "
            "`workbench.feedrate.bound`, a convex program over the whole path, its solution checked against every constraint).")  # fmt: skip
    lines = []
    if kinematic is not None:
        lines.append(f"- kinematic optimum of the LP: {kinematic.metrics['physics']['cycle_time_s']:.2f} s (max contour error {kinematic.metrics['physics']['max_contour_error_mm'] * 1e3:.0f} µm)")
    if bound is not None:
        lines.append(f"- time-optimal bound: {bound.time_s:.3f} s ({bound.intervals} intervals; solved in {bound.solve_s:.1f} s)")
    if reference is not None and "conservative" in reference.metrics:
        d = reference.metrics["conservative"]
        lines.append(f"- conservative at the seed's tolerance {reference.tolerance_mm:g} mm: {d['cycle_time_s']:.2f} s (scale {d.get('scale', float('nan')):.3g})")
    blocks = [
        Text(text + ("\n\n" + "\n".join(lines) if lines else "")),
        Table(
            ("tolerance (mm)", "E_max (mm; physics-based throughout, DT and oracle only without calibration)", *(f"{LABELS[m]}: {what}" for m in shown for what in ("cycle (s)", "max contour (µm)", "samples over"))),
            tuple(rows),
            caption="Cycle time and measured contour error against the tolerance (air)",
        ),
        svg_figure(_sweep_figure(pts, kinematic, bound, reference), name="sweep", caption="Left: cycle time against the tolerance (open markers: the tolerance is violated); the dashed and dotted lines are the kinematic floors. Right: the largest measured contour error against the tolerance."),
    ]
    miss = [p["tolerance_mm"] for p in pts if p.get("oracle_meets") and p.get("dt_meets") is False]
    if any("oracle_meets" in p for p in pts):
        blocks.insert(1, Text("At every tolerance where the oracle meets it, the DT-based run " + ("meets it too." if not miss else f"**does not** at {', '.join(format(t, 'g') for t in miss)} mm.")))
    metrics = {
        "dt_misses_where_oracle_meets_mm": miss,
        "points": pts,
        "kinematic_optimum_s": kinematic.metrics["physics"]["cycle_time_s"] if kinematic is not None else None,
        "time_optimal_bound_s": bound.time_s if bound is not None else None,
        "bound_intervals": bound.intervals if bound is not None else None,
    }
    return Section(title=title, blocks=tuple(blocks), metrics=metrics)
