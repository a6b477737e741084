"""Bode figure of an identification: measured H1 against the fitted model(s), coherence, residual.

Four panels sharing a log-frequency axis: magnitude (dB), phase (deg), coherence, relative error
``|G - H1| / |H1|`` (%). The frequencies fitted are shaded (the band asked for lighter); points below the coherence threshold are drawn
faint. :func:`bode_plot` builds the figure; :func:`bode_figure` writes it as SVG or PNG (by the
file's suffix), atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from workbench.identify.axis import AxisModel
from workbench.identify.tffit import discrete_response


def bode_figure(model: AxisModel, path: str | os.PathLike, *, reference: tuple[str, np.ndarray, np.ndarray] | None = None, title: str = "") -> Path:
    """Draw ``model`` (with its measured FRF) to ``path`` (``.svg`` or ``.png``), atomically.

    ``reference``: an optional ``(label, num, den)`` drawn for comparison (e.g. the nominal Eq. 16
    of the machine a simulated log came from).
    """
    import matplotlib.pyplot as plt

    from workbench.files import atomic_outputs

    p = Path(path)
    fmt = p.suffix.lower().lstrip(".")
    if fmt not in ("svg", "png"):
        from workbench.errors import OutputError

        raise OutputError(f"{p}: figure format {fmt!r}: expected .svg or .png")
    fig = bode_plot(model, reference=reference, title=title)
    with atomic_outputs(p) as (tmp,):
        fig.savefig(tmp, format=fmt, dpi=130)
    plt.close(fig)
    return p


def bode_plot(
    model: AxisModel,
    *,
    reference: tuple[str, np.ndarray, np.ndarray] | None = None,
    title: str = "",
    mag_lim_db: tuple[float, float] | None = None,
    f_lim_hz: tuple[float, float] | None = None,
):
    """The Bode figure of ``model`` as a matplotlib ``Figure`` (the caller saves and closes it).

    ``mag_lim_db``, ``f_lim_hz``: fixed axis limits, so that figures compared side by side share
    their scales (default: matplotlib's autoscale, frequency from half the band's start to Nyquist).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frf = model.frf
    nyq = 0.5 / model.ts
    f_lo = max(0.5 * model.band_hz[0], 0.5) if np.isfinite(model.band_hz[0]) else 0.5
    f_model = np.geomspace(f_lo, nyq * 0.999, 800)
    w_model = 2 * np.pi * f_model
    # (label, response at any omega, colour, line style)
    curves = [(f"identified ({model.method}, orders {model.orders[0]},{model.orders[1]})", model.response, "C0", "-")]
    if model.frf_fit is not None and model.method != "frf":
        curves.append(("FRF fit alone (SK + LM)", model.frf_fit.response, "C2", "--"))
    if reference is not None:
        label, num, den = reference
        curves.append((label, lambda omega: discrete_response(num, den, model.ts, omega), "k", ":"))
    truth = model.truth if model.truth and "num" in model.truth else None
    if truth is not None:
        curves.append(("truth (the simulator's linear dynamics)", lambda omega: discrete_response(truth["num"], truth["den"], model.ts, omega), "C1", "-."))

    fig, axes = plt.subplots(4, 1, figsize=(8.5, 10), sharex=True, gridspec_kw={"height_ratios": [3, 3, 1.4, 1.8]})
    ax_m, ax_p, ax_c, ax_r = axes
    if frf is not None:
        sel = (frf.f_hz >= f_lo) & (frf.f_hz <= nyq)
        f = frf.f_hz[sel]
        h = frf.h1[sel]
        coh = frf.coherence[sel]
        thr = float(model.settings.get("min_coherence", 0.8))
        good = coh >= thr
        for mask, alpha, lab in ((good, 0.9, "measured H1"), (~good, 0.25, f"measured H1, coherence < {thr:g}")):
            if mask.any():
                ax_m.plot(f[mask], 20 * np.log10(np.abs(h[mask])), ".", ms=2.5, color="C3", alpha=alpha, label=lab, rasterized=True)
                ax_p.plot(f[mask], np.degrees(np.angle(h[mask])), ".", ms=2.5, color="C3", alpha=alpha, rasterized=True)
        ax_c.plot(f, coh, color="C3", lw=1, rasterized=True)  # one point per FRF bin: an image in the SVG (a 150 s test has thousands)
        ax_c.axhline(thr, color="0.5", lw=0.8, ls="--")
        for label, resp, color, ls in curves:
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = np.abs(resp(frf.omega[sel]) - h) / np.abs(h) * 100
            ax_r.plot(f[good], rel[good], color=color, ls=ls, lw=1, label=label, rasterized=True)
        ax_r.set_yscale("log")
    if truth is not None:
        g_t = discrete_response(truth["num"], truth["den"], model.ts, w_model)
        with np.errstate(divide="ignore", invalid="ignore"):
            ax_r.plot(f_model, np.abs(model.response(w_model) - g_t) / np.abs(g_t) * 100, color="C1", lw=1.8, label="identified vs truth: |G - G_true| / |G_true|")
        ax_r.set_yscale("log")
    for label, resp, color, ls in curves:
        g = resp(w_model)
        ax_m.plot(f_model, 20 * np.log10(np.abs(g)), color=color, ls=ls, lw=1.4, label=label)
        ax_p.plot(f_model, np.degrees(np.angle(g)), color=color, ls=ls, lw=1.4)
    # shaded: the frequencies the fit used (the band's points with coherence over the threshold),
    # one span per run of them; the band asked for (wider where the coherence dropped) is lighter
    spans = [tuple(model.band_hz)]
    used = None
    if frf is not None:
        used = good & (f >= model.band_hz[0]) & (f <= model.band_hz[1])
        edges = np.flatnonzero(np.diff(np.concatenate([[0], used.astype(int), [0]])))
        spans = []
        for a, b in zip(edges[::2], edges[1::2]):  # runs of fitted points; gaps under 5 % of the frequency merged
            if spans and f[a] - spans[-1][1] < 0.05 * f[a]:
                spans[-1] = (spans[-1][0], f[b - 1])
            else:
                spans.append((f[a], f[b - 1]))
    for ax in axes:
        if used is not None:
            ax.axvspan(model.band_hz[0], model.band_hz[1], color="0.97", zorder=0)
        for lo, hi in spans:
            ax.axvspan(lo, hi, color="0.90", zorder=0)
        ax.grid(True, which="both", lw=0.3)
    ax_m.set_xscale("log")
    ax_m.set_ylabel("magnitude (dB)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_ylim(-185, 185)
    ax_c.set_ylabel("coherence")
    ax_c.set_ylim(0, 1.05)
    ax_r.set_ylabel("|G - H1| / |H1| (%)")
    ax_r.set_xlabel("frequency (Hz)")
    ax_m.legend(fontsize=7, loc="lower left")
    if frf is not None or truth is not None:
        ax_r.legend(fontsize=7, loc="upper left")
    poles = ", ".join(f"{r.f_hz:.1f} Hz/ζ {r.zeta:.3f}" for r in model.poles if np.isfinite(r.f_hz) and r.z.imag >= 0)
    note = ""
    if model.method == "sampled":
        note = "\nH1 aliases this drive's impulsive acceleration; the identified model comes from the samples themselves (sampled-data fit)"
    fig.suptitle(title or f"axis {model.axis}: measured vs identified (shaded: the points fitted{'' if frf is None else ', ' + ' + '.join(f'{lo:.0f}-{hi:.0f} Hz' for lo, hi in spans[:4])}; lighter: the band asked for)\npoles {poles}{note}", fontsize=9)
    if mag_lim_db is not None:
        ax_m.set_ylim(*mag_lim_db)
    if f_lim_hz is not None:
        ax_m.set_xlim(*f_lim_hz)
    fig.tight_layout()
    return fig
