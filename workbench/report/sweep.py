"""The summary section of a sweep (``workbench sweep``): counts, failures, the table of every
point and figures of the metrics across the first axis; called by the pipeline machinery through
a hook :mod:`workbench.driver` installs (the machinery imports no report module)."""

from __future__ import annotations


def sweep_section(res):
    """The summary: counts, failures, the table, and figures of the metrics across the first axis."""
    import numpy as np

    from workbench.report.section import Section, Table, Text, svg_figure

    t = res.table
    ok = t[t["status"] == "ok"]
    failed = t[t["status"] != "ok"]
    mcols = [c for c in t.columns if c.startswith("m.") and t[c].dtype.kind in "fiub"]
    axes = [f"axis.{a}" for a in res.sweep.axes]
    text = (
        f"Pipeline `{res.sweep.pipeline.name}`, {len(t)} points ({' × '.join(a + ' (' + str(t['axis.' + a].nunique()) + ')' for a in res.sweep.axes)}) on "
        f"{res.engine} with {res.workers} workers in {res.wall_s:.1f} s: {len(ok)} ok, {len(failed)} failed; "
        f"{int(t['steps_computed'].sum())} steps computed, {int(t['steps_cached'].sum())} from the cache. The table is in `results.parquet` (one row per point)."
    )
    blocks: list = [Text(text)]
    if len(failed):
        blocks.append(Table(("point", "settings", "error"), tuple((r.point, r.overrides, r.error) for r in failed.itertuples()), caption="Failed points"))
    shown = mcols[:8]
    cols = ("point", *[a.removeprefix("axis.") for a in axes], "status", *[c.removeprefix("m.") for c in shown])

    def cell(v):
        if isinstance(v, float):
            return "-" if not np.isfinite(v) else f"{v:.4g}"
        return str(v)

    rows = tuple(tuple(cell(row[k]) for k in ("point", *axes, "status", *shown)) for row in t.to_dict("records"))
    more = f" (the first {len(shown)} of {len(mcols)} metrics; all in results.parquet)" if len(mcols) > len(shown) else ""
    blocks.append(Table(cols, rows, caption="Points" + more))
    if shown and len(ok):
        blocks.append(svg_figure(_figure(ok, axes, shown[:6]), name="metrics", caption=f"The metrics across {axes[0].removeprefix('axis.')}" + (", one line per value of the other axes" if len(axes) > 1 else "") + "."))
    metrics = {"points": len(t), "ok": int(len(ok)), "failed": int(len(failed)), "wall_s": res.wall_s, "engine": res.engine, "workers": res.workers,
               "failures": [{"point": r.point, "error": r.error} for r in failed.itertuples()]}  # fmt: skip
    return Section(title=res.sweep.title, blocks=tuple(blocks), metrics=metrics, files={"results.parquet": _parquet(res.table)})


def _parquet(table) -> bytes:
    import io

    buf = io.BytesIO()
    table.to_parquet(buf, index=False)
    return buf.getvalue()


def _figure(ok, axes, metrics):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    k = len(metrics)
    fig, axs = plt.subplots(1, k, figsize=(3.3 * k + 0.5, 3.0), squeeze=False, layout="constrained")
    x = axes[0]
    xs = ok[x]
    numeric = xs.map(lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)).all()
    cats = list(dict.fromkeys(xs)) if not numeric else None
    groups = ok.groupby([a for a in axes[1:]], sort=False) if len(axes) > 1 else [((), ok)]
    for ax, m in zip(axs[0], metrics):
        for i, (g, sub) in enumerate(groups):
            order = np.argsort(sub[x].to_numpy()) if numeric else np.argsort([cats.index(v) for v in sub[x]])
            xv = sub[x].to_numpy()[order] if numeric else np.array([cats.index(v) for v in sub[x]])[order]
            label = ", ".join(str(v) for v in (g if isinstance(g, tuple) else (g,))) or None
            ax.plot(xv, sub[m].to_numpy(dtype=float)[order], "o-", lw=1.0, ms=4, color=f"C{i % 10}", label=label)
        if cats is not None:
            ax.set_xticks(range(len(cats)), [str(c) for c in cats], rotation=30, ha="right", fontsize=7)
        ax.set_xlabel(x.removeprefix("axis."))
        ax.set_title(m.removeprefix("m."), fontsize=8)
        ax.grid(True, lw=0.3)
    if len(axes) > 1:
        axs[0][0].legend(fontsize=6, title=", ".join(a.removeprefix("axis.") for a in axes[1:]), title_fontsize=6)
    return fig
