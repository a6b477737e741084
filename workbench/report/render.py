"""Writing a report: ``index.html`` (self-contained), ``report.md``, ``metrics.json``, figures.

``index.html`` has everything inline (CSS, SVG figures, tables) and loads nothing from anywhere;
``report.md`` refers to the same figures as files under ``figures/``. ``metrics.json`` is for
programs: every section's metrics under its step's name, and the provenance (pipeline file and
hash, input hashes, parameters as resolved, package versions, git commit, date, wall time and
cache use of every step). Layout of ``metrics.json``::

    format = "feedrate-twin.report", version = 1
    pipeline   {name, title, description, file, sha256, overrides}
    provenance {created_utc, git_commit, versions}
    inputs     [{path, sha256, steps}]
    steps      {name: {function, produces, params, inputs, key, cached, wall_s, computed_wall_s}}
    wall_s     the run's wall time
    metrics    {step name: the section's metrics}
"""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

from workbench.errors import PipelineError
from workbench.report.section import Figure, Section, Table, Text

FORMAT = "feedrate-twin.report"
VERSION = 1

_CSS = """
body{font:15px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1b1f24;background:#fff}
main{max-width:1000px;margin:0 auto;padding:24px 28px 60px}
h1{font-size:26px;margin:8px 0 4px}h2{font-size:20px;margin:36px 0 8px;border-bottom:1px solid #d8dee4;padding-bottom:4px}
.meta{color:#57606a;font-size:13px}
table{border-collapse:collapse;margin:8px 0 18px;font-size:13px;max-width:100%}
th,td{border:1px solid #d0d7de;padding:3px 8px;text-align:left;vertical-align:top;overflow-wrap:anywhere}
th{background:#f6f8fa}td.num{text-align:right;font-variant-numeric:tabular-nums}
caption{text-align:left;font-weight:600;padding:4px 0;font-size:13px}
figure{margin:10px 0 24px}figure svg{max-width:100%;height:auto;display:block}
figcaption{color:#57606a;font-size:13px;margin-top:4px}
code{background:#f6f8fa;padding:0 3px;border-radius:3px;font-size:90%}
nav ol{margin:4px 0;padding-left:22px}
.cached{color:#1a7f37}.ran{color:#9a6700}
"""


def finite_json(v):
    """``v`` with every non-finite float replaced by ``None`` and tuples by lists (strict JSON)."""
    import math

    if isinstance(v, dict):
        return {str(k): finite_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [finite_json(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item") and callable(v.item):  # numpy scalars
        return finite_json(v.item())
    return v


def _inline(text: str) -> str:
    """HTML of one line of the Markdown subset (escaped first)."""
    t = html.escape(text, quote=False)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", t)
    # links to files of the report folder only (relative, no scheme: nothing is fetched)
    t = re.sub(r"\[([^\]]+)\]\(([^)\s:]+)\)", r'<a href="\2">\1</a>', t)
    return t


def markdown_html(md: str) -> str:
    """The Markdown subset of :class:`~workbench.report.section.Text` as HTML."""
    out = []
    for para in re.split(r"\n\s*\n", md.strip()):
        lines = para.splitlines()
        if all(l.lstrip().startswith("- ") for l in lines):
            out.append("<ul>" + "".join(f"<li>{_inline(l.lstrip()[2:])}</li>" for l in lines) + "</ul>")
        else:
            out.append(f"<p>{_inline(' '.join(l.strip() for l in lines))}</p>")
    return "\n".join(out)


def _is_num(cell: str) -> bool:
    return bool(re.fullmatch(r"[-+−]?[\d.]+(e[-+]?\d+)?( ?%)?|-", cell.strip()))


def _table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in t.columns)
    rows = "".join(
        "<tr>" + "".join(f"<td class=\"num\">{html.escape(c)}</td>" if _is_num(c) else f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in t.rows
    )
    cap = f"<caption>{_inline(t.caption)}</caption>" if t.caption else ""
    return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"


def _table_md(t: Table) -> str:
    def cell(c: str) -> str:
        return c.replace("|", "\\|").replace("\n", " ")

    lines = []
    if t.caption:
        lines.append(f"**{t.caption}**\n")
    lines.append("| " + " | ".join(cell(c) for c in t.columns) + " |")
    lines.append("|" + "|".join("---:" if all(_is_num(r[i]) for r in t.rows) and t.rows else "---" for i in range(len(t.columns))) + "|")
    lines.extend("| " + " | ".join(cell(c) for c in r) + " |" for r in t.rows)
    return "\n".join(lines)


def _anchor(i: int, title: str) -> str:
    return f"s{i}-" + re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")[:40]


def provenance_tables(record: dict) -> list[Table]:
    """The provenance of a run (from the ``metrics.json`` document) as tables."""
    p = record["pipeline"]
    prov = record["provenance"]
    head = Table(
        ("what", "value"),
        (
            ("pipeline file", p["file"]),
            ("pipeline sha256", p["sha256"]),
            ("overrides (--set)", ", ".join(p["overrides"]) or "none"),
            ("git commit", prov["git_commit"]),
            ("created (UTC)", prov["created_utc"]),
            ("wall time", f"{record['wall_s']:.2f} s"),
        ),
        caption="Run",
    )
    inputs = Table(("input file", "sha256", "used by"), tuple((i["path"], i["sha256"], ", ".join(i["steps"])) for i in record["inputs"]), caption="Input files")
    steps = Table(
        ("step", "function", "result", "wall time (s)", "parameters as resolved"),
        tuple(
            (
                name,
                s["function"],
                "from cache" if s["cached"] else "computed",
                f"{s['wall_s']:.3f}" + (f" (computed in {s['computed_wall_s']:.3f})" if s["cached"] and s.get("computed_wall_s") is not None else ""),
                ", ".join(f"{k}={json.dumps(v, ensure_ascii=False)}" for k, v in s["params"].items()) or "-",
            )
            for name, s in record["steps"].items()
        ),
        caption="Steps, in run order",
    )
    versions = Table(("package", "version"), tuple(prov["versions"].items()), caption="Package versions")
    env = prov.get("environment") or {}
    if env.get("constraints"):
        differs = env.get("differs") or {}
        rows = (("constraints file", env["constraints"]), ("its sha256", env["sha256"]), ("pinned versions", str(env["pinned"])),
                ("installed versions that differ", "; ".join(f"{k}: {v}" for k, v in differs.items()) or "none: the versions CI tests"),
                ("pinned, not installed", ", ".join(env.get("not_installed") or []) or "none"))  # fmt: skip
        return [head, inputs, steps, versions, Table(("what", "value"), rows, caption="Environment (the tested one: constraints.txt)")]
    return [head, inputs, steps, versions]


def write_report(dest: Path, record: dict, sections: list[tuple[str, Section]]) -> list[Path]:
    """Write the report files of one run into the (empty, temporary) folder ``dest``.

    ``record`` is the ``metrics.json`` document without ``metrics`` (added here from the
    sections); ``sections`` are ``(step name, Section)`` in report order. Returns the paths written.
    """
    written: list[Path] = []
    files: dict[str, str] = {}
    metrics: dict = {}
    (dest / "figures").mkdir()
    for step_name, sec in sections:
        metrics[step_name] = sec.metrics
        for fname, data in sec.files.items():
            if fname in files or fname in ("index.html", "report.md", "metrics.json", "figures") or "/" in fname or fname.startswith("."):
                raise PipelineError(f"step {step_name}: report file {fname!r} is taken (by {files.get(fname, 'the report itself')})")
            files[fname] = step_name
            (dest / fname).write_bytes(data)
            written.append(dest / fname)
    doc = finite_json(dict(record, metrics=metrics))
    title = record["pipeline"]["title"]
    desc = record["pipeline"]["description"]
    prov = record["provenance"]
    summary = (
        f"Pipeline <code>{html.escape(Path(record['pipeline']['file']).name)}</code> · commit <code>{html.escape(prov['git_commit'][:12])}</code> · "
        f"{html.escape(prov['created_utc'])} · {record['wall_s']:.1f} s · "
        f"{sum(1 for s in record['steps'].values() if s['cached'])} of {len(record['steps'])} steps from the cache"
    )
    all_sections = [*sections, ("provenance", Section("Provenance", tuple(provenance_tables(doc))))]
    toc = "".join(f'<li><a href="#{_anchor(i, s.title)}">{html.escape(s.title)}</a></li>' for i, (_, s) in enumerate(all_sections))
    body_html: list[str] = []
    body_md: list[str] = [f"# {title}", "", desc, "", f"Commit `{prov['git_commit']}`, {prov['created_utc']}, {record['wall_s']:.1f} s.", ""]
    for i, (step_name, sec) in enumerate(all_sections):
        body_html.append(f'<section id="{_anchor(i, sec.title)}"><h2>{html.escape(sec.title)}</h2>')
        body_md.append(f"## {sec.title}\n")
        for b in sec.blocks:
            if isinstance(b, Text):
                body_html.append(markdown_html(b.markdown))
                body_md.append(b.markdown.strip() + "\n")
            elif isinstance(b, Table):
                body_html.append(_table_html(b))
                body_md.append(_table_md(b) + "\n")
            elif isinstance(b, Figure):
                fname = f"figures/{step_name}-{b.name}.svg"
                (dest / fname).write_text(b.svg, encoding="utf-8")
                written.append(dest / fname)
                cap = f"<figcaption>{_inline(b.caption)}</figcaption>" if b.caption else ""
                body_html.append(f"<figure>{b.svg}{cap}</figure>")
                body_md.append(f"![{b.caption or b.name}]({fname})\n" + (f"\n*{b.caption}*\n" if b.caption else ""))
            else:  # pragma: no cover - Section's type says what a block is
                raise TypeError(f"unknown report block {type(b).__name__}")
        body_html.append("</section>")
    page = (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<meta name=\"viewport\" content=\"width=device-width,initial-scale=1\"><title>{html.escape(title)}</title>"
        f"<style>{_CSS}</style></head><body><main>"
        f"<h1>{html.escape(title)}</h1><p class=\"meta\">{summary}</p>"
        + (markdown_html(desc) if desc else "")
        + f"<nav><ol>{toc}</ol></nav>"
        + "\n".join(body_html)
        + "</main></body></html>\n"
    )
    (dest / "index.html").write_text(page, encoding="utf-8")
    (dest / "report.md").write_text("\n".join(body_md), encoding="utf-8")
    (dest / "metrics.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    written += [dest / "index.html", dest / "report.md", dest / "metrics.json"]
    return written
