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
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from workbench.errors import OutputError, StepFailed, WorkbenchError
from workbench.pipeline.cache import StepCache, default_cache_dir, file_hash, step_key


def _recorded(v):
    """A step's parameters as the run record keeps them: a non-finite number as the string
    ``"inf"``, ``"-inf"`` or ``"nan"`` (the record is strict JSON, where it would become ``null``,
    which also means "left out": ``e_max_mm = inf`` and no ``e_max_mm`` are different requests)."""
    import math

    if isinstance(v, dict):
        return {k: _recorded(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_recorded(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def _named(v) -> str:
    """A step input as the report names it: a file relative to the checkout, a step by its name."""
    from workbench.provenance import repo_path

    return repo_path(v) if isinstance(v, Path) else str(v)
from workbench.pipeline.plan import Plan, PlannedStep


class Reporter(Protocol):
    """What the runner tells about its progress (see :mod:`workbench.pipeline.progress`)."""

    def start(self, index: int, total: int, step: PlannedStep) -> None: ...
    def status(self, message: str, name: str | None = None) -> None: ...
    def done(self, outcome: StepOutcome) -> None: ...
    def close(self) -> None: ...


class _Silent:
    def start(self, index, total, step):
        pass

    def status(self, message, name=None):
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


def _step_error(s, exc: BaseException | None, *, kind: str = "", message: str = "") -> StepFailed:
    """The StepFailed of step ``s``: a user-facing error (WorkbenchError) or an internal one."""
    if exc is not None:
        kind, message = ("user" if isinstance(exc, WorkbenchError) else type(exc).__name__), str(exc)
    if kind == "user":
        return StepFailed(f"step {s.name} ({s.spec.name}) failed: {message}", step=s.name)
    return StepFailed(f"step {s.name} ({s.spec.name}) failed with an internal error: {kind}: {message}", step=s.name, internal=True)


_QUEUE = None  # a worker's progress queue (set by _init_worker)


def _init_worker(queue) -> None:
    """A worker process of a parallel run: its progress queue, BLAS on one thread (the workers
    share the cores; the closed loops run on one thread in any case)."""
    global _QUEUE
    _QUEUE = queue
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def _compute_in_worker(step_name: str, function, args: list, kwargs: dict, takes_progress: bool):
    """One step's function in a worker (the function itself: pickled by its module and name, so the
    worker imports its module as any import would): ``("ok", value, wall_s)`` or ``("error", kind,
    message, traceback)`` (the error as text: whatever it holds need not pickle)."""
    import traceback

    t0 = time.perf_counter()
    if takes_progress:
        kwargs["progress"] = lambda message: _QUEUE.put((step_name, message))
    try:
        value = function(*args, **kwargs)
    except WorkbenchError as exc:
        return ("error", "user", str(exc), "")
    except Exception as exc:  # noqa: BLE001 - a bug in a step: named by the runner, with its traceback
        return ("error", type(exc).__name__, str(exc), traceback.format_exc())
    return ("ok", value, time.perf_counter() - t0)


def default_jobs() -> int:
    """The steps a run computes at once by default: one per core."""
    return max(1, os.cpu_count() or 1)


def _producers(s: PlannedStep) -> list[str]:
    """The names of the steps whose values step ``s`` takes."""
    names = []
    for name, inp in s.spec.inputs.items():
        v = s.inputs[name]
        if inp.kind != "file" and v is not None:
            names.extend(v if isinstance(v, tuple) else (v,))
    return names


@dataclass
class _RunState:
    """What a run holds while its steps run: the cache and the reporter, each finished step's value
    and outcome, each started step's cache key, and every input file with the steps that read it."""

    cache: StepCache
    use_cache: bool
    rep: Reporter
    values: dict[str, Any] = field(default_factory=dict)
    keys: dict[str, str] = field(default_factory=dict)
    outcomes: dict[str, StepOutcome] = field(default_factory=dict)
    input_files: dict[Path, list[str]] = field(default_factory=dict)

    def ready(self, s: PlannedStep) -> bool:
        """Whether every step that ``s`` takes a value from is done."""
        return all(u in self.values for u in _producers(s))

    def finish(self, s: PlannedStep, value, outcome: StepOutcome) -> None:
        """Step ``s`` done: its value and outcome kept, the reporter told."""
        self.values[s.name] = value
        self.outcomes[s.name] = outcome
        self.rep.done(outcome)


def _arguments_and_key(s: PlannedStep, state: _RunState) -> tuple[list, str]:
    """The step's arguments and cache key (its inputs are done); its input files are noted in ``state``."""
    from workbench.pipeline.registry import code_version

    key_inputs: dict[str, Any] = {}
    args: list[Any] = []
    for name, inp in s.spec.inputs.items():
        v = s.inputs[name]
        if inp.kind == "file":
            paths = v if isinstance(v, tuple) else ((v,) if v is not None else ())
            for f in paths:
                state.input_files.setdefault(f, []).append(s.name)
            hashes = [{"path": str(f), "sha256": file_hash(f)} for f in paths]
            key_inputs[name] = hashes if isinstance(v, tuple) else (hashes[0] if hashes else None)
            args.append(v)
        elif isinstance(v, tuple):
            key_inputs[name] = [state.keys[u] for u in v]
            args.append(tuple(state.values[u] for u in v))
        else:
            key_inputs[name] = state.keys[v] if v is not None else None
            args.append(state.values[v] if v is not None else None)
    return args, step_key(s.spec.name, code_version(s.spec.name), s.params, key_inputs)


def _start_pool(jobs: int, n_steps: int):
    """The worker processes of a parallel run and their progress queue; ``(None, None)`` for a serial one."""
    if not (jobs > 1 and n_steps > 1):
        return None, None
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")  # no inherited threads or locks
    queue = ctx.Queue()
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(queue,))
    return pool, queue


def _compute_here(s: PlannedStep, args: list, kwargs: dict, key: str, t0: float, state: _RunState) -> None:
    """Step ``s`` computed in this process, its result cached and finished."""
    if s.spec.takes_progress:
        kwargs["progress"] = (lambda name: lambda message: state.rep.status(message, name))(s.name)
    try:
        value = s.spec.func(*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - a bug in a step: name it, keep the traceback as the cause
        raise _step_error(s, exc) from exc
    wall = time.perf_counter() - t0
    state.cache.store(key, value, {"step": s.spec.name, "name": s.name, "wall_s": wall, "created": time.time()})
    state.finish(s, value, StepOutcome(s.name, s.spec.name, key, False, wall))


def _start_step(s: PlannedStep, index: int, total: int, state: _RunState, pool, running: dict) -> None:
    """Step ``s`` (its inputs are done) from the cache, handed to a worker (``pool``; then in
    ``running``: future -> (step, key, t0)), or computed here."""
    state.rep.start(index, total, s)
    t0 = time.perf_counter()
    args, key = _arguments_and_key(s, state)
    state.keys[s.name] = key
    found, value, meta = state.cache.load(key) if state.use_cache else (False, None, {})
    if found:
        state.finish(s, value, StepOutcome(s.name, s.spec.name, key, True, time.perf_counter() - t0, meta.get("wall_s")))
        return
    kwargs = dict(s.params)
    if pool is not None:
        running[pool.submit(_compute_in_worker, s.name, s.spec.func, args, kwargs, s.spec.takes_progress)] = (s, key, t0)
        return
    _compute_here(s, args, kwargs, key, t0, state)


def _collect_finished(running: dict, queue, state: _RunState) -> None:
    """Waits a little for the workers: passes their progress messages on, caches and finishes the
    steps they are done with, and raises the failure of a step that failed."""
    done, _ = wait(list(running), timeout=0.2, return_when=FIRST_COMPLETED)
    while not queue.empty():  # progress messages of the steps running
        name, message = queue.get_nowait()
        state.rep.status(message, name)
    for fut in done:
        s, key, t0 = running.pop(fut)
        result = fut.result()
        if result[0] == "error":
            _, kind, message, tb = result
            err = _step_error(s, None, kind=kind, message=message)
            if tb:
                err.__cause__ = RuntimeError(f"in the worker process:\n{tb}")
            raise err
        _, value, wall = result
        state.cache.store(key, value, {"step": s.spec.name, "name": s.name, "wall_s": wall, "created": time.time()})
        state.finish(s, value, StepOutcome(s.name, s.spec.name, key, False, time.perf_counter() - t0))


def _schedule(plan: Plan, state: _RunState, pool, queue, jobs: int) -> None:
    """Every step of ``plan`` run: each starts when its inputs are done, in the plan's order, at most
    ``jobs`` at once in the workers of ``pool`` (one at a time in this process without a pool)."""
    index = {s.name: i for i, s in enumerate(plan.steps)}
    running: dict = {}  # future -> (step, key, t0)
    pending = list(plan.steps)
    while pending or running:
        for s in list(pending):  # start what is ready, in the plan's order
            if pool is not None and len(running) >= jobs:
                break
            if not state.ready(s):
                continue
            pending.remove(s)
            _start_step(s, index[s.name], len(plan.steps), state, pool, running)
        if not running:
            if pending and not any(state.ready(s) for s in pending):
                raise StepFailed(f"steps {', '.join(s.name for s in pending)}: their inputs never came (a bug in the plan's order)", step=pending[0].name, internal=True)
            continue
        _collect_finished(running, queue, state)


def _run_steps(plan: Plan, state: _RunState, jobs: int) -> None:
    """:func:`_schedule` with its worker processes (``jobs`` > 1), which are stopped whatever happens."""
    pool = None
    try:
        pool, queue = _start_pool(jobs, len(plan.steps))
        _schedule(plan, state, pool, queue, jobs)
    except BaseException:  # a failed step or Ctrl-C: the steps still running are not waited for
        if pool is not None:
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
        state.rep.close()


def _run_record(plan: Plan, outcomes: list[StepOutcome], input_files: dict[Path, list[str]], wall: float) -> dict:
    """The run record (``metrics.json`` without the sections' metrics): the pipeline, the provenance,
    the input files with their hashes, every step's function, parameters, inputs, key and timing
    (``outcomes`` in the plan's order), and the run's wall time (s)."""
    from workbench.provenance import provenance, repo_path

    return {
        "format": "feedrate-twin.report",
        "version": 1,
        "pipeline": {
            "name": plan.name,
            "title": plan.title,
            "description": plan.description,
            "file": repo_path(plan.path),
            "sha256": plan.sha256,
            "overrides": list(plan.overrides),
            **({"machine": repo_path(plan.machine)} if plan.machine is not None else {}),
        },
        "provenance": provenance(),
        "inputs": [{"path": repo_path(f), "sha256": file_hash(f), "steps": names} for f, names in input_files.items()],
        "steps": {
            o.name: {
                "function": o.function,
                "produces": plan.step(o.name).spec.produces,
                "params": _recorded(plan.step(o.name).params),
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


def run_pipeline(
    plan: Plan,
    out_dir: str | os.PathLike,
    *,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    reporter: Reporter | None = None,
    jobs: int = 1,
) -> RunResult:
    """Run every step of ``plan`` (from the cache where possible) and write the report to ``out_dir``.

    ``use_cache=False`` recomputes every step (and refreshes its cache entry). ``jobs`` > 1
    computes up to that many steps at once, each in a worker process (a step starts when its
    inputs are done, in the plan's order; the results, cache keys and report are those of a run
    with ``jobs = 1``, to the last bits that a LAPACK call of an ill-conditioned fit gives in
    another process or another place in memory: the order scan's fits of orders 7-8 move by up to
    1e-4 relative between runs of the same code, measured; the closed loops run on one BLAS thread
    either way).
    Raises :class:`~workbench.errors.StepFailed` naming the step if one fails; then nothing is
    written to ``out_dir``.
    """
    out = Path(out_dir).resolve()
    check_out_dir(out, plan)
    if not (isinstance(jobs, int) and jobs >= 1):
        raise OutputError(f"jobs: expected a whole number >= 1, found {jobs!r}")
    state = _RunState(cache=StepCache(cache_dir if cache_dir is not None else default_cache_dir()), use_cache=use_cache, rep=reporter or _Silent())
    t_run = time.perf_counter()
    _run_steps(plan, state, jobs)
    outcomes = [state.outcomes[s.name] for s in plan.steps]  # in the plan's order
    wall = time.perf_counter() - t_run
    record = _run_record(plan, outcomes, state.input_files, wall)
    sections = [(s.name, state.values[s.name]) for s in plan.steps if s.spec.produces == "section"]
    written = write_report_folder(out, record, sections)
    return RunResult(plan=plan, out_dir=out, outcomes=outcomes, values=state.values, wall_s=wall, written=written)


def write_report_folder(out: Path, record: dict, sections) -> list[Path]:
    """The report folder ``out`` written whole or not at all (beside it, then renamed), by the
    report package's ``write_report`` (a hook :mod:`workbench.driver` installs)."""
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
