"""Sweeps: one pipeline over a grid of settings, or over a set of recorded logs, as Dask tasks.

A sweep file (TOML; format in ``pipelines/README.md``, "Sweeps")::

    [sweep]
    name = "tolerance_toolpath"            # names the output folder (default: the file's name)
    pipeline = "../pipelines/x.toml"       # relative to the sweep file
    metrics = ["report.dt.cycle_time_s"]   # dotted paths into metrics.json's "metrics" (default: every scalar)

    [grid]                                 # the Cartesian product of its axes
    "comparison.v_max_mm_s" = [20.0, 30.0] #   an axis of one setting (STEP.KEY, as --set)
    tolerance = [                          #   a named axis of settings that go together
      { "comparison.tolerance_mm" = 0.1, "comparison.e_max_mm" = 0.08 },
      { "comparison.tolerance_mm" = 0.15, "comparison.e_max_mm" = 0.12 },
    ]

    [logs]                                 # or: one run per recorded log
    glob = "../datasets/butterfly_*.mcap"  # relative to the sweep file
    input = "air.path"                     # the file input of the pipeline each log goes to

Data flow::

    load_sweep ──► SweepPoint (overrides) × N ──► Dask: run_point on the workers
                                                   (load_pipeline + run_pipeline, same step cache;
                                                    only the flattened metrics come back)
                                  ◄── as completed: progress, results table ──► results.parquet,
                                                                               index.html / report.md / metrics.json

A point that fails (a setting its pipeline refuses, a step that fails) is a row with its error;
the sweep goes on. Run again, finished points come from the step cache (nothing recomputed): a
sweep that was interrupted resumes. On a cluster of several machines the cache must be on storage
every worker sees (``--cache-dir``), else each worker resumes only its own points.
"""

from __future__ import annotations

import glob as _glob
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from workbench.errors import PipelineError, WorkbenchError
from workbench.pipeline.registry import installer

_SWEEP_KEYS = ("name", "title", "description", "pipeline", "metrics")
_TOP = ("sweep", "grid", "logs")


@dataclass(frozen=True)
class SweepPoint:
    """One run of the pipeline: ``overrides`` as ``--set`` takes them; ``label`` axis -> value (for tables)."""

    index: int
    id: str
    label: dict
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file: the pipeline and its points."""

    path: Path
    name: str
    title: str
    description: str
    pipeline: Path
    axes: tuple[str, ...]
    points: tuple[SweepPoint, ...]
    metrics: tuple[str, ...] | None = None
    sha256: str = ""


def _toml_value(v: Any) -> str:
    """A value as the TOML text of ``--set STEP.KEY=VALUE``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise PipelineError(f"a sweep value must be a number, string, boolean or list, found {v!r}")


def _short(v: Any) -> str:
    return Path(v).name if isinstance(v, str) and ("/" in v or v.endswith((".json", ".toml", ".mcap", ".csv", ".parquet"))) else (v if isinstance(v, str) else json.dumps(v))


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read and validate a sweep file (every axis names a step and a parameter or input of the pipeline)."""
    from workbench.pipeline.plan import load_pipeline

    p = Path(path)
    where = str(p)
    try:
        raw = p.read_bytes()
        doc = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise PipelineError(f"{where}: no such sweep file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{where}: not valid TOML: {exc}") from None
    for k in doc:
        if k not in _TOP:
            raise PipelineError(f"{where}: unknown top-level key {k!r}; a sweep has [sweep], and [grid] or [logs]")
    head = doc.get("sweep")
    if not isinstance(head, dict) or "pipeline" not in head:
        raise PipelineError(f"{where}: expected a table [sweep] with pipeline = \"PIPELINE.toml\"")
    for k in head:
        if k not in _SWEEP_KEYS:
            raise PipelineError(f"{where}: sweep.{k}: unknown key; expected one of {', '.join(_SWEEP_KEYS)}")
    pipe = (p.parent / head["pipeline"]).resolve()
    plan = load_pipeline(pipe)  # the pipeline as written must be valid
    steps = {s.name: s for s in plan.steps}

    def check_key(key: str, blame: str) -> tuple[str, str, bool]:
        step_name, dot, k = key.partition(".")
        if not dot or step_name not in steps:
            raise PipelineError(f"{blame}: {key!r}: expected STEP.KEY with STEP a step of {pipe.name} ({', '.join(steps)})")
        spec = steps[step_name].spec
        if k not in spec.params and k not in spec.inputs:
            raise PipelineError(f"{blame}: {key!r}: step {step_name} ({spec.name}) has no parameter or input {k!r}; it has {', '.join([*spec.params, *spec.inputs])}")
        return step_name, k, k in spec.inputs and spec.inputs[k].kind == "file"

    def setting(key: str, value: Any, blame: str) -> str:
        _, _, is_file = check_key(key, blame)
        if is_file and isinstance(value, str):  # a file relative to the sweep file
            f = Path(value).expanduser()
            value = str(f if f.is_absolute() else (p.parent / f).resolve())
        return f"{key}={_toml_value(value)}"

    grid, logs = doc.get("grid"), doc.get("logs")
    if (grid is None) == (logs is None):
        raise PipelineError(f"{where}: give either [grid] (settings) or [logs] (recorded runs), not {'both' if grid is not None else 'neither'}")
    axes: list[tuple[str, list[tuple[dict, list[str]]]]] = []  # name -> [(label, overrides)]
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise PipelineError(f"{where}: grid: expected at least one axis, e.g. \"comparison.v_max_mm_s\" = [20.0, 30.0]")
        for name, values in grid.items():
            blame = f"{where}: grid.{name}" if "." not in name else f"{where}: grid.\"{name}\""
            if not isinstance(values, list) or not values:
                raise PipelineError(f"{blame}: expected a non-empty list of values")
            vals = []
            for v in values:
                if isinstance(v, dict):  # a named axis: settings that go together
                    if not v:
                        raise PipelineError(f"{blame}: an empty table of settings")
                    vals.append(({name: ", ".join(f"{k.partition('.')[2]}={_short(x)}" for k, x in v.items())}, [setting(k, x, blame) for k, x in v.items()]))
                else:
                    if "." not in name:
                        raise PipelineError(f"{blame}: the values of a named axis are tables {{ \"STEP.KEY\" = value, ... }}; a single setting is \"STEP.KEY\" = [values]")
                    vals.append(({name: _short(v) if isinstance(v, str) else v}, [setting(name, v, blame)]))
            axes.append((name, vals))
    else:
        if not isinstance(logs, dict) or set(logs) - {"glob", "input"} or not isinstance(logs.get("glob"), str) or not isinstance(logs.get("input"), str):
            raise PipelineError(f"{where}: logs: expected glob = \"PATTERN\" and input = \"STEP.INPUT\"")
        _, _, is_file = check_key(logs["input"], f"{where}: logs.input")
        if not is_file:
            raise PipelineError(f"{where}: logs.input: {logs['input']!r} is not a file input of its step")
        pattern = logs["glob"] if Path(logs["glob"]).is_absolute() else str(p.parent / logs["glob"])
        files = sorted(Path(f).resolve() for f in _glob.glob(pattern, recursive=True) if Path(f).is_file())
        if not files:
            raise PipelineError(f"{where}: logs.glob: no file matches {logs['glob']!r} (looked for {pattern})")
        axes.append(("log", [({"log": f.name}, [f"{logs['input']}={_toml_value(str(f))}"]) for f in files]))
    points: list[SweepPoint] = []
    combos: list[tuple[dict, list[str]]] = [({}, [])]
    for _, vals in axes:
        combos = [({**lab, **lab2}, ov + ov2) for lab, ov in combos for lab2, ov2 in vals]
    for i, (lab, ov) in enumerate(combos):
        pid = f"p{i:04d}-" + hashlib.sha256("\n".join(ov).encode()).hexdigest()[:8]
        points.append(SweepPoint(index=i, id=pid, label=lab, overrides=tuple(ov)))
    metrics = head.get("metrics")
    if metrics is not None and (not isinstance(metrics, list) or not all(isinstance(m, str) for m in metrics)):
        raise PipelineError(f"{where}: sweep.metrics: expected a list of dotted paths into metrics.json's metrics, e.g. [\"report.dt.cycle_time_s\"]")
    name = head.get("name", p.stem)
    return Sweep(
        path=p.resolve(), name=name, title=head.get("title", name), description=head.get("description", ""), pipeline=pipe,
        axes=tuple(n for n, _ in axes), points=tuple(points), metrics=tuple(metrics) if metrics else None, sha256=hashlib.sha256(raw).hexdigest(),
    )  # fmt: skip


def flatten(doc: Any, prefix: str = "") -> dict[str, Any]:
    """Every scalar of a nested metrics document as ``{"a.b.c": value}`` (lists are left out)."""
    out: dict[str, Any] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(doc, (bool, int, float, str)) or doc is None:
        out[prefix[:-1]] = doc
    return out


def run_point(pipeline: str, overrides: tuple[str, ...], cache_dir: str | None, metrics: tuple[str, ...] | None, use_cache: bool = True, install=None) -> dict:
    """One point of a sweep, as a Dask task runs it: the pipeline with ``overrides`` through the runner
    and its step cache, the report in a temporary folder; returns the flattened metrics only (the
    step values stay on the worker) with ``status`` (ok / failed), ``error``, ``wall_s``,
    ``steps_computed`` and ``steps_cached``. Never raises for a point's own failure. ``install``: the
    function that installs the steps (:func:`workbench.pipeline.registry.installer`), called first
    (a Dask worker is another process)."""
    from workbench.pipeline.plan import load_pipeline
    from workbench.pipeline.runner import run_pipeline

    if install is not None:
        install()

    t0 = time.perf_counter()
    row: dict[str, Any] = {"status": "ok", "error": "", "steps_computed": 0, "steps_cached": 0}
    tmp = tempfile.mkdtemp(prefix="workbench-sweep-")
    try:
        plan = load_pipeline(pipeline, overrides=list(overrides))
        result = run_pipeline(plan, Path(tmp) / "report", cache_dir=cache_dir, use_cache=use_cache)
        doc = json.loads((result.out_dir / "metrics.json").read_text())["metrics"]
        flat = flatten(doc)
        if metrics:
            missing = [m for m in metrics if m not in flat]
            if missing:
                raise PipelineError(f"sweep.metrics: {', '.join(missing)}: not in the pipeline's metrics.json")
            flat = {m: flat[m] for m in metrics}
        row.update({f"m.{k}": v for k, v in flat.items()})
        row["steps_computed"] = len(result.computed)
        row["steps_cached"] = len(result.outcomes) - len(result.computed)
    except WorkbenchError as exc:
        row.update(status="failed", error=str(exc))
    except Exception as exc:  # noqa: BLE001 - a bug in a step: recorded, the sweep goes on
        row.update(status="failed", error=f"internal error: {type(exc).__name__}: {exc}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    row["wall_s"] = time.perf_counter() - t0
    return row


@dataclass
class SweepResult:
    """A finished sweep: the table (one row per point, in point order) and where it was written."""

    sweep: Sweep
    table: Any  # pandas.DataFrame
    out_dir: Path | None
    wall_s: float
    engine: str
    workers: int
    interrupted: bool = False
    written: list[Path] = field(default_factory=list)


def _client(scheduler: str | None, workers: int | None, processes: bool, memory_limit: str | None):
    """A Dask client: the cluster at ``scheduler``, else a local cluster of ``workers`` (default: one per core)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError) as exc:
            raise PipelineError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=processes, memory_limit=memory_limit or "auto", dashboard_address=None)
    return Client(cluster), cluster


def run_sweep(
    sweep: Sweep,
    out_dir: str | os.PathLike | None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    serial: bool = False,
    processes: bool = True,
    memory_limit: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    progress: Callable[[str], None] | None = None,
    on_row: Callable[[SweepPoint, dict], None] | None = None,
) -> SweepResult:
    """Run every point of ``sweep`` (Dask: ``scheduler`` or a local cluster; ``serial``: in this
    process, no engine) and write ``results.parquet`` and the summary report to ``out_dir``
    (atomically; ``None``: write nothing). ``on_row`` is called as each point finishes (a
    ``KeyboardInterrupt`` from it, or from the user, stops the sweep: the finished points stay in
    the cache and nothing is written)."""
    import pandas as pd

    say = progress or (lambda m: None)
    cache = None if cache_dir is None else str(cache_dir)
    t0 = time.perf_counter()
    rows: dict[int, dict] = {}
    n = len(sweep.points)

    def finish(pt: SweepPoint, row: dict) -> None:
        rows[pt.index] = row
        what = "ok" if row["status"] == "ok" else f"FAILED: {row['error']}"
        say(f"[{len(rows)}/{n}] {pt.id} {json.dumps(pt.label, ensure_ascii=False)}: {what} ({row['wall_s']:.1f} s, {row['steps_computed']} steps computed)")
        if on_row is not None:
            on_row(pt, row)

    if serial:
        engine, nworkers = "serial", 1
        for pt in sweep.points:
            finish(pt, run_point(str(sweep.pipeline), pt.overrides, cache, sweep.metrics, use_cache, installer()))
    else:
        from distributed import as_completed

        client, cluster = _client(scheduler, workers, processes, memory_limit)
        try:
            nworkers = len(client.nthreads())
            engine = f"dask {scheduler or 'local cluster'}"
            say(f"{n} points on {nworkers} Dask workers ({scheduler or 'local cluster'})")
            futures = {
                client.submit(run_point, str(sweep.pipeline), pt.overrides, cache, sweep.metrics, use_cache, installer(), key=f"{sweep.name}-{pt.id}-{os.getpid()}-{time.time_ns()}", pure=False): pt
                for pt in sweep.points
            }
            try:
                for fut in as_completed(futures):
                    finish(futures[fut], fut.result())
            except BaseException:
                client.cancel(list(futures))
                raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    table = _uniform_columns(pd.DataFrame(
        [{"point": pt.id, **{f"axis.{k}": v for k, v in pt.label.items()}, "overrides": " ".join(pt.overrides), **rows[pt.index]} for pt in sweep.points]
    ))  # fmt: skip
    wall = time.perf_counter() - t0
    result = SweepResult(sweep=sweep, table=table, out_dir=None, wall_s=wall, engine=engine, workers=nworkers)
    if out_dir is not None:
        result.out_dir = Path(out_dir).resolve()
        result.written = _write(result)
    return result


def _write(res: SweepResult) -> list[Path]:
    """results.parquet and the summary report (index.html, report.md, metrics.json), atomically."""
    from workbench.errors import OutputError
    from workbench.pipeline.cache import file_hash
    from workbench.pipeline.registry import report_hook
    from workbench.pipeline.runner import write_report_folder
    from workbench.provenance import provenance, repo_path

    out = res.out_dir
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "results.parquet").is_file())):
        raise OutputError(f"{out}: exists and is not a sweep's output; choose another --out")
    sections = [("sweep", report_hook("sweep_section")(res))]
    record = {
        "format": "feedrate-twin.sweep",
        "version": 1,
        "pipeline": {"name": res.sweep.name, "title": res.sweep.title, "description": res.sweep.description, "file": repo_path(res.sweep.path), "sha256": res.sweep.sha256, "overrides": []},
        "provenance": provenance(),
        "inputs": [{"path": repo_path(res.sweep.pipeline), "sha256": file_hash(res.sweep.pipeline), "steps": ["every point"]}],
        # the points as the report's "steps": from the cache when none of their steps was computed
        "steps": {
            row["point"]: {"function": "run_point", "produces": "metrics", "params": {"set": row["overrides"].split(" ") if row["overrides"] else []},
                           "inputs": {}, "key": row["point"], "cached": row["status"] == "ok" and row["steps_computed"] == 0, "wall_s": row["wall_s"]}
            for row in res.table.to_dict("records")
        },  # fmt: skip
        "wall_s": res.wall_s,
    }
    return write_report_folder(out, record, sections)


def _uniform_columns(table):
    """The table with every column of mixed Python types (a grid of ``[5, 0, "abc"]``, or
    ``[5, true]``) stored as text (JSON for what is not a string), so that every point's row can be
    written (Parquet columns have one type; a mixed one failed the whole sweep's output)."""
    for col in table.columns:
        if table[col].dtype != object:
            continue
        kinds = {type(v) for v in table[col] if v is not None and not (isinstance(v, float) and math.isnan(v))}
        if len(kinds) > 1:
            table[col] = [v if v is None or isinstance(v, str) or (isinstance(v, float) and math.isnan(v)) else json.dumps(v) for v in table[col]]
    return table
