"""Running a :class:`~workbench.pipeline.plan.Plan`: steps in order, cached, then the report.

This is the one impure part of the pipeline machinery: it calls the (pure) step functions, keeps
their results in the step cache (:mod:`workbench.pipeline.cache`) and writes the report folder.
The report is written into a temporary folder beside the destination and moved into place only
when every step has succeeded and every file is written; a failure leaves the destination as it
was (no report, or the previous one) and names the failing step.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from workbench.errors import OutputError, StepFailed, WorkbenchError
from workbench.pipeline.cache import StepCache, default_cache_dir, file_hash, step_key


def _named(v) -> str:
    """A step input as the report names it: a file relative to the checkout, a step by its name."""
    from workbench.provenance import repo_path

    return repo_path(v) if isinstance(v, Path) else str(v)
from workbench.pipeline.plan import Plan, PlannedStep


class Reporter(Protocol):
    """What the runner tells about its progress (see :mod:`workbench.pipeline.progress`)."""

    def start(self, index: int, total: int, step: PlannedStep) -> None: ...
    def status(self, message: str) -> None: ...
    def done(self, outcome: StepOutcome) -> None: ...
    def close(self) -> None: ...


class _Silent:
    def start(self, index, total, step):
        pass

    def status(self, message):
        pass

    def done(self, outcome):
        pass

    def close(self):
        pass


@dataclass(frozen=True)
class StepOutcome:
    """How one step went: ``cached`` if its result came from the cache (then ``computed_wall_s`` is
    the wall time of the run that computed it)."""

    name: str
    function: str
    key: str
    cached: bool
    wall_s: float
    computed_wall_s: float | None = None


@dataclass
class RunResult:
    """A finished run: the report folder, every step's outcome, the values (by step name)."""

    plan: Plan
    out_dir: Path
    outcomes: list[StepOutcome]
    values: dict[str, Any]
    wall_s: float
    written: list[Path] = field(default_factory=list)

    @property
    def computed(self) -> list[str]:
        return [o.name for o in self.outcomes if not o.cached]


def check_out_dir(out_dir: Path, plan: Plan) -> None:
    """Refuse an output folder that would overwrite something that is not one of our reports."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: exists and is not a folder; choose another --out")
    inputs = {f for s in plan.steps for f in s.files()} | {plan.path}
    for f in inputs:
        if f == out_dir or out_dir in f.parents:
            raise OutputError(f"{out_dir}: holds the input {f}; choose another --out (inputs are never modified)")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "metrics.json").is_file():
        raise OutputError(f"{out_dir}: exists, is not empty and is not a report of `workbench run`; choose another --out")


def run_pipeline(
    plan: Plan,
    out_dir: str | os.PathLike,
    *,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    reporter: Reporter | None = None,
) -> RunResult:
    """Run every step of ``plan`` (from the cache where possible) and write the report to ``out_dir``.

    ``use_cache=False`` recomputes every step (and refreshes its cache entry). Raises
    :class:`~workbench.errors.StepFailed` naming the step if one fails; then nothing is written
    to ``out_dir``.
    """
    from workbench.pipeline.registry import code_version
    from workbench.provenance import provenance, repo_path

    out = Path(out_dir).resolve()
    check_out_dir(out, plan)
    cache = StepCache(cache_dir if cache_dir is not None else default_cache_dir())
    rep = reporter or _Silent()
    t_run = time.perf_counter()
    values: dict[str, Any] = {}
    keys: dict[str, str] = {}
    outcomes: list[StepOutcome] = []
    input_files: dict[Path, list[str]] = {}
    try:
        for i, s in enumerate(plan.steps):
            rep.start(i, len(plan.steps), s)
            t0 = time.perf_counter()
            key_inputs: dict[str, Any] = {}
            args: list[Any] = []
            for name, inp in s.spec.inputs.items():
                v = s.inputs[name]
                if inp.kind == "file":
                    paths = v if isinstance(v, tuple) else ((v,) if v is not None else ())
                    for f in paths:
                        input_files.setdefault(f, []).append(s.name)
                    hashes = [{"path": str(f), "sha256": file_hash(f)} for f in paths]
                    key_inputs[name] = hashes if isinstance(v, tuple) else (hashes[0] if hashes else None)
                    args.append(v)
                elif isinstance(v, tuple):
                    key_inputs[name] = [keys[u] for u in v]
                    args.append(tuple(values[u] for u in v))
                else:
                    key_inputs[name] = keys[v] if v is not None else None
                    args.append(values[v] if v is not None else None)
            key = step_key(s.spec.name, code_version(s.spec.name), s.params, key_inputs)
            keys[s.name] = key
            found, value, meta = cache.load(key) if use_cache else (False, None, {})
            if found:
                outcome = StepOutcome(s.name, s.spec.name, key, True, time.perf_counter() - t0, meta.get("wall_s"))
            else:
                kwargs = dict(s.params)
                if s.spec.takes_progress:
                    kwargs["progress"] = rep.status
                try:
                    value = s.spec.func(*args, **kwargs)
                except WorkbenchError as exc:
                    raise StepFailed(f"step {s.name} ({s.spec.name}) failed: {exc}", step=s.name) from exc
                except Exception as exc:  # noqa: BLE001 - a bug in a step: name it, keep the traceback as the cause
                    raise StepFailed(
                        f"step {s.name} ({s.spec.name}) failed with an internal error: {type(exc).__name__}: {exc}", step=s.name, internal=True
                    ) from exc
                wall = time.perf_counter() - t0
                cache.store(key, value, {"step": s.spec.name, "name": s.name, "wall_s": wall, "created": time.time()})
                outcome = StepOutcome(s.name, s.spec.name, key, False, wall)
            values[s.name] = value
            outcomes.append(outcome)
            rep.done(outcome)
    finally:
        rep.close()
    wall = time.perf_counter() - t_run
    record = {
        "format": "feedrate-twin.report",
        "version": 1,
        "pipeline": {
            "name": plan.name,
            "title": plan.title,
            "description": plan.description,
            "file": repo_path(plan.path),
            "sha256": plan.sha256,
            "overrides": list(plan.overrides),
        },
        "provenance": provenance(),
        "inputs": [{"path": repo_path(f), "sha256": file_hash(f), "steps": names} for f, names in input_files.items()],
        "steps": {
            o.name: {
                "function": o.function,
                "produces": plan.step(o.name).spec.produces,
                "params": plan.step(o.name).params,
                "inputs": {k: (list(map(_named, v)) if isinstance(v, tuple) else (_named(v) if v is not None else None)) for k, v in plan.step(o.name).inputs.items()},
                "key": o.key,
                "cached": o.cached,
                "wall_s": o.wall_s,
                "computed_wall_s": o.computed_wall_s if o.cached else o.wall_s,
            }
            for o in outcomes
        },
        "wall_s": wall,
    }
    sections = [(s.name, values[s.name]) for s in plan.steps if s.spec.produces == "section"]
    written = write_report_folder(out, record, sections)
    return RunResult(plan=plan, out_dir=out, outcomes=outcomes, values=values, wall_s=wall, written=written)


def write_report_folder(out: Path, record: dict, sections) -> list[Path]:
    """The report folder ``out`` written whole or not at all (beside it, then renamed), by the
    report package's ``write_report`` (:data:`~workbench.pipeline.registry.REPORT_HOOKS`)."""
    from workbench.pipeline.registry import report_hook

    write_report = report_hook("write_report")

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create its folder: {exc.strerror}") from None
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it owner-only; the report folder gets the user's umask, as any folder would
    old = None
    try:
        written = write_report(tmp, record, sections)
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
            os.rmdir(old)
            os.rename(out, old)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not out.exists():
            os.rename(old, out)  # put the previous report back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return [out / p.relative_to(tmp) for p in written]
