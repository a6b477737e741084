"""The README's figures, generated from the committed main-job report (issue 23).

The README quotes the §3.3 comparison between two markers; the block is written from
``reports/committed/paper/metrics.json`` by :func:`results_block` and checked against it by
``tests/test_repo.py``, so the README and the committed report cannot drift apart. Refresh after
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
    lines = ["| scenario | " + " | ".join(name for _, name in METHODS) + " |", "|---" * (len(METHODS) + 1) + "|"]
    compute = []
    for sc in ("air", "machining"):
        r = mm[f"{sc}_report"]
        cons = r.get("conservative")
        paper = r.get("paper", {}).get("dt_faster_than_conservative_pct")
        lines.append(f"| {sc} | " + " | ".join(_cell(r[k], k, cons, paper) if k in r else "–" for k, _ in METHODS) + " |")
        compute.append(f"{sc} {r['dt']['compute_over_motion']:.2f}")
        lp = r["dt"]["lp_solve_ms"]
    seed = [mm.get(k) for k in ("seed_margin_report", "seed_margin_machining_report")]
    out = ["\n".join(lines), ""]
    if all(seed):
        out.append(
            "At the seed's fixed margin and n2 = 2 the DT-based run gives "
            + "; ".join(f"{sc} {s['dt']['cycle_time_s']:.2f} s, {s['dt']['tolerance_violation_samples']} samples over, max {1e3 * s['dt']['max_contour_error_mm']:.0f} µm" for sc, s in zip(("air", "machining"), seed))
            + "."
        )
    out.append(f"DT-based compute / motion (this 2-core machine, goal 0.05): {', '.join(compute)}; its window LP's median solve {lp['median']:.2f} ms (machining).")
    return "\n".join(out)


def committed_block() -> str:
    return results_block(json.loads((COMMITTED / "metrics.json").read_text()))


def readme_block(text: str) -> str:
    """The block between the markers of a README's ``text``."""
    return text[text.index(BEGIN) + len(BEGIN): text.index(END)].strip()


def main() -> int:
    readme = REPO / "README.md"
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        print(f"error: README.md: the markers of the results block are missing ({BEGIN!r} ... {END!r})", file=sys.stderr)
        return 2
    new = text[: text.index(BEGIN) + len(BEGIN)] + "\n\n" + committed_block() + "\n\n" + text[text.index(END):]
    readme.write_text(new)
    print("README.md: results block rewritten from reports/committed/paper/metrics.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
