"""The README's figures, generated from the committed main-job report (issue 23).

The README quotes the §3.3 comparison between two markers; the block is written from
``reports/committed/paper/metrics.json`` by :func:`results_block` and checked against it by
``tests/test_repo.py``, so the README and the committed report cannot drift apart. The other
main-job figures its prose quotes (§3.1, the twin) are written to ``figures.txt`` beside the
committed report by :func:`figures_text`, which the README's marked paragraphs are held to. Refresh after
the committed report changes::

    python -m workbench.report.readme          # rewrites the block in README.md
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
COMMITTED = REPO / "reports" / "committed" / "paper"
BEGIN = "<!-- results: generated from reports/committed/paper/metrics.json by `python -m workbench.report.readme`; do not edit by hand -->"
END = "<!-- end of results -->"
METHODS = (("conservative", "conservative"), ("physics", "physics-based"), ("dt", "DT-based"), ("oracle", "oracle"))


def _cell(m: dict, method: str, conservative: dict | None, paper_pct: float | None) -> str:
    over = m["tolerance_violation_samples"]
    text = f"{m['cycle_time_s']:.2f} s, {1e3 * m['max_contour_error_mm']:.0f} µm, " + (f"**{over} over**" if over else "0 over")
    if method == "conservative":
        text = f"{m['cycle_time_s']:.2f} s (scale {m.get('scale', 1.0):.3f}), {1e3 * m['max_contour_error_mm']:.0f} µm, {over} over"
    elif method == "dt" and conservative is not None:
        gain = 100 * (1 - m["cycle_time_s"] / conservative["cycle_time_s"])
        text += f": {gain:.1f} % faster than conservative" + (f" (seed {paper_pct:.1f} %)" if paper_pct is not None else "")
    return text


def results_block(metrics: dict) -> str:
    """The README's results (Markdown) from a main-job ``metrics.json`` (its ``metrics`` mapping)."""
    mm = metrics["metrics"]
    head = ["| scenario | " + " | ".join(name for _, name in METHODS) + " |", "|---" * (len(METHODS) + 1) + "|"]
    chain = []
    if all(f"{sc}_chain_report" in mm for sc in ("air", "machining")):  # the analyst's chain leads (issue 37)
        chain = ["The analyst's chain (Ĝ identified from the machine's own feed-chirp test, every method planned with it):", "", *head]
        for sc in ("air", "machining"):
            r = mm[f"{sc}_chain_report"]
            chain.append(f"| {sc} | " + " | ".join(_cell(r[k], k, r.get("conservative"), None) if k in r else "–" for k, _ in METHODS) + " |")
        chain += ["", "The seed's chain (Eq. 16, the machine file's nominal model, as Ĝ), the reproduction:", ""]
    lines = [*chain, *head]
    compute, windows = [], []
    for sc in ("air", "machining"):
        r = mm[f"{sc}_report"]
        cons = r.get("conservative")
        paper = r.get("paper", {}).get("dt_faster_than_conservative_pct")
        lines.append(f"| {sc} | " + " | ".join(_cell(r[k], k, cons, paper) if k in r else "–" for k, _ in METHODS) + " |")
        compute.append(f"{sc} {r['dt']['compute_over_motion']:.2f}")
        lp = r["dt"]["lp_solve_ms"]
        wc = r["dt"].get("window_compute_ms")
        if wc:
            windows.append(f"{sc} {wc['max']:.0f} ms")
            window_ms = wc["window_ms"]
    seed = [mm.get(k) for k in ("seed_margin_report", "seed_margin_machining_report")]
    out = ["\n".join(lines), ""]
    if all(seed):
        out.append(
            "At the seed's fixed margin and n2 = 2 the DT-based run gives "
            + "; ".join(f"{sc} {s['dt']['cycle_time_s']:.2f} s, {s['dt']['tolerance_violation_samples']} samples over, max {1e3 * s['dt']['max_contour_error_mm']:.0f} µm" for sc, s in zip(("air", "machining"), seed))
            + "."
        )
    from workbench.report.feedrate import GOAL_COMPUTE_OVER_MOTION as goal

    met = all(mm[f"{sc}_report"]["dt"]["compute_over_motion"] <= goal for sc in ("air", "machining"))
    out.append(f"DT-based compute / motion (this 2-core machine, goal {goal:g}: {'met' if met else 'not met'}): {', '.join(compute)}; its window LP's median solve {lp['median']:.2f} ms (machining)"
               + (f"; its slowest window's compute {', '.join(windows)} of a {window_ms:.0f} ms window." if windows else "."))
    return "\n".join(out)


def figures_text(metrics: dict) -> str:
    """The main-job figures the README's prose quotes (§3.1, the twin's prediction errors), rounded as
    quoted, one per line: ``reports/committed/paper/figures.txt``, which the README's marked
    paragraphs are held to (``tests/test_repo.py``)."""
    mm = metrics["metrics"]
    out = []
    s = mm.get("sec31")
    if s:
        b = s["base"]
        red = [v["reduction_pct"] for v in s["variants"]]
        out += [
            f"sec31 base: physics only {1e3 * b['rms_physics_mm']:.0f} µm RMS, hybrid {1e3 * b['rms_without_im_mm']:.0f} µm, with the internal model {1e3 * b['rms_with_im_mm']:.0f} µm",
            f"sec31 base: with the internal model the error changes by {-b['reduction_pct']:+.1f} % (seed {-s['paper_reduction_pct']:+.1f} %)",
            f"sec31 variants: {len(red)}, with the internal model the error changes by {-max(red):+.1f} % to {-min(red):+.1f} %",
        ]
        mm_only = [v["reduction_pct"] for v in s["variants"] if v["params"].get("feature_unit", "mm") == "mm"]
        if len(mm_only) < len(red):
            out.append(f"sec31 variants in mm: {len(mm_only)}, with the internal model the error changes by {-max(mm_only):+.1f} % to {-min(mm_only):+.1f} %")
        for v in s["variants"]:
            if v["params"].get("feature_unit") == "m":
                out.append(
                    f"sec31 in the seed's SI (features in m): physics only {1e3 * v['rms_physics_mm']:.0f} µm RMS, hybrid {1e3 * v['rms_without_im_mm']:.0f} µm, "
                    f"with the internal model {1e3 * v['rms_with_im_mm']:.0f} µm: the error changes by {-v['reduction_pct']:+.1f} % (seed {-s['paper_reduction_pct']:+.1f} %)"
                )
    for key, t in sorted(mm.get("twin", {}).items()):
        out.append(
            f"twin {key} ({t['physics']}): physics only {1e3 * t['rms_physics_mm']:.1f} µm RMS, hybrid {1e3 * t['rms_hybrid_mm']:.1f} µm "
            f"({t['reduction_vs_physics_pct']:.1f} % less; seed {t['paper_reduction_pct']:.1f} %), with the internal model {1e3 * t['rms_hybrid_im_mm']:.1f} µm "
            f"({t['reduction_by_im_pct']:+.1f} %; at {', '.join(f'{f:.1f}' for f in t['internal_model_hz']) or 'no'} Hz)"
        )
    return "\n".join(out) + "\n"


def committed_block() -> str:
    return results_block(json.loads((COMMITTED / "metrics.json").read_text()))


def readme_block(text: str) -> str:
    """The block between the markers of a README's ``text``."""
    return text[text.index(BEGIN) + len(BEGIN): text.index(END)].strip()


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m workbench.report.readme", description="Rewrite the README's results block and reports/committed/paper/figures.txt from the committed report's metrics.json.")
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if either is out of date")
    args = ap.parse_args(argv)
    readme = REPO / "README.md"
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        print(f"error: README.md: the markers of the results block are missing ({BEGIN!r} ... {END!r})", file=sys.stderr)
        return 2
    from workbench.files import atomic_outputs

    metrics = json.loads((COMMITTED / "metrics.json").read_text())
    new = text[: text.index(BEGIN) + len(BEGIN)] + "\n\n" + results_block(metrics) + "\n\n" + text[text.index(END):]
    figures = figures_text(metrics)
    figures_path = COMMITTED / "figures.txt"
    if args.check:
        stale = [name for name, now, want in (("README.md", text, new), ("reports/committed/paper/figures.txt", figures_path.read_text() if figures_path.exists() else "", figures)) if now != want]
        print(f"out of date: {', '.join(stale)} (run python -m workbench.report.readme)" if stale else "README.md and reports/committed/paper/figures.txt are up to date")
        return 1 if stale else 0
    with atomic_outputs(readme, figures_path) as (tmp_readme, tmp_figures):
        tmp_readme.write_text(new)
        tmp_figures.write_text(figures)
    print("README.md: results block rewritten from reports/committed/paper/metrics.json; reports/committed/paper/figures.txt written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
