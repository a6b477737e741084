"""``workbench run | sweep | steps``: declarative pipelines, sweeps of them, and the step reference."""

from __future__ import annotations

import sys

from workbench.cli.common import positive_int


def add_parsers(sub) -> None:
    """``run`` and ``sweep``."""
    run = sub.add_parser(
        "run",
        help="run a declarative pipeline (pipelines/*.toml) and write its report",
        description="Validate a pipeline file (format: pipelines/README.md), run its steps in order with a step cache "
        "(an unchanged step is not run again), and write DIR/index.html, DIR/report.md and DIR/metrics.json. "
        "Nothing is written if the file is invalid or a step fails.",
    )
    run.add_argument("pipeline", metavar="PIPELINE.toml", help="pipeline file")
    run.add_argument("--out", metavar="DIR", help="report folder (default reports/<pipeline name>; a previous report there is replaced)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="STEP.KEY=VALUE", help="override a parameter or input of a step (TOML value; repeatable)")
    run.add_argument("--machine", metavar="FILE.toml", help="a machine file that replaces the machine of every step that has one (the simulated tests, the nominal models, "
                     "the plans and the truth behind the oracle); schema: datasets/machines/reference_machine.toml")
    run.add_argument("--no-cache", action="store_true", help="recompute every step (the cache is refreshed)")
    run.add_argument("--cache-dir", metavar="DIR", help="step cache (default $WORKBENCH_CACHE_DIR, else ~/.cache/feedrate-twin)")
    run.add_argument("--check", action="store_true", help="validate the pipeline and print its steps in run order; run nothing")
    run.add_argument("--jobs", type=positive_int, metavar="N", help="steps computed at once, each in a process of its own (default: one per core; "
                     "1: all in this process). The results are the same for any N but for the last digits of ill-conditioned fits "
                     "(the order scan's highest orders differ between runs, N = 1 too: docs/develop.md)")
    run.set_defaults(func=_cmd_run)

    sweep = sub.add_parser(
        "sweep",
        help="run a pipeline over a grid of settings or a set of logs, as Dask tasks",
        description="Run the pipeline of SWEEP.toml once per point of its [grid] (or per file of its [logs]) as Dask tasks, "
        "on a local cluster (one worker per core) or on an existing one (--scheduler), through the same runner and step "
        "cache: a failing point is recorded with its error, a sweep run again resumes from the cache. Writes "
        "DIR/results.parquet (one row per point) and a summary report DIR/index.html, report.md, metrics.json. "
        "Format: pipelines/README.md, \"Sweeps\".",
    )
    sweep.add_argument("sweep", metavar="SWEEP.toml", help="sweep file")
    sweep.add_argument("--out", metavar="DIR", help="output folder (default reports/<sweep name>; a previous sweep's output there is replaced)")
    sweep.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786 (default: a local cluster)")
    sweep.add_argument("--workers", type=int, metavar="N", help="workers of the local cluster (default: one per core)")
    sweep.add_argument("--memory-limit", metavar="SIZE", help="memory per worker of the local cluster, e.g. 2GiB (default: the machine's memory shared out)")
    sweep.add_argument("--serial", action="store_true", help="run the points one after the other in this process (no engine)")
    sweep.add_argument("--no-cache", action="store_true", help="recompute every step of every point")
    sweep.add_argument("--cache-dir", metavar="DIR", help="step cache (default $WORKBENCH_CACHE_DIR, else ~/.cache/feedrate-twin); on a cluster: storage every worker sees")
    sweep.add_argument("--check", action="store_true", help="validate the sweep file and print its points; run nothing")
    sweep.set_defaults(func=_cmd_sweep)


def add_steps_parser(sub) -> None:
    """``steps``."""
    steps = sub.add_parser(
        "steps",
        help="list the pipeline step functions, their inputs and parameters",
        description="List the step functions a pipeline file can name, with their inputs, parameters (type, default, unit) and what they produce.",
    )
    steps.add_argument("name", nargs="?", help="show one step function")
    steps.set_defaults(func=_cmd_steps)


def _cmd_run(args) -> int:
    from pathlib import Path

    import workbench.driver  # noqa: F401 - the steps installed
    from workbench.errors import StepFailed
    from workbench.pipeline import load_pipeline, run_pipeline
    from workbench.pipeline.progress import reporter_for

    if args.machine is not None and Path(args.machine).is_file():  # a machine file that does not load stops the run before any step
        from workbench.errors import PipelineError, WorkbenchError
        from workbench.machine import load_machine

        try:
            load_machine(args.machine)
        except WorkbenchError as exc:
            raise PipelineError(f"--machine {args.machine}: not a machine file: {exc}") from None
    plan = load_pipeline(args.pipeline, overrides=args.overrides, machine=args.machine)
    out = Path(args.out) if args.out else Path("reports") / plan.name
    from workbench.pipeline.runner import check_out_dir

    check_out_dir(out.resolve(), plan)
    if args.check:
        from workbench.provenance import repo_path

        def shown(v):  # a step's name, a list of them, or a file (relative to the repository)
            if isinstance(v, tuple) and v and isinstance(v[0], str):
                return "/".join(v)
            return repo_path(v) if isinstance(v, Path) else v

        print(f"{args.pipeline}: valid; {len(plan.steps)} steps in run order (with the parameters that differ from the step's defaults):")
        for s in plan.steps:
            ins = ", ".join(f"{k}={shown(v)}" for k, v in s.inputs.items() if v not in (None, ()))
            changed = [f"{k}={v}" for k, v in s.params.items() if k in s.spec.params and v != s.spec.params[k].default and not (isinstance(v, tuple) and list(v) == s.spec.params[k].default)]
            print(f"  {s.name} = {s.spec.name}({ins}) -> {s.spec.produces}" + (f"; {', '.join(changed)}" if changed else ""))
        return 0
    print(f"running {args.pipeline} ({len(plan.steps)} steps) -> {out}", file=sys.stderr)
    try:
        from workbench.pipeline.runner import default_jobs

        result = run_pipeline(plan, out, cache_dir=args.cache_dir, use_cache=not args.no_cache, reporter=reporter_for(sys.stderr), jobs=args.jobs or default_jobs())
    except StepFailed as exc:
        if exc.internal:
            import traceback

            traceback.print_exception(exc.__cause__, file=sys.stderr)
            print(f"error: {exc} (a bug: please report it with the traceback above); nothing was written", file=sys.stderr)
            return 1
        print(f"error: {exc}; nothing was written", file=sys.stderr)
        return 2
    n = len(result.outcomes)
    ran = result.computed
    if not ran:
        print(f"all {n} steps from the cache: nothing to recompute (--no-cache forces); report rewritten in {result.wall_s:.2f} s")
    else:
        print(f"{len(ran)} of {n} steps computed ({', '.join(ran)}), {n - len(ran)} from the cache, in {result.wall_s:.1f} s")
    print(f"wrote {result.out_dir / 'index.html'}, report.md, metrics.json")
    return 0


def _cmd_sweep(args) -> int:
    from pathlib import Path

    import workbench.driver  # noqa: F401 - the steps installed
    from workbench.pipeline.sweep import load_sweep, run_sweep

    sw = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("reports") / sw.name
    if args.check:
        print(f"{args.sweep}: valid; pipeline {sw.pipeline.name}, {len(sw.points)} points over {', '.join(sw.axes)}:")
        for pt in sw.points:
            print(f"  {pt.id}  " + " ".join(f"--set {o}" for o in pt.overrides))
        return 0
    if args.workers is not None and args.workers < 1:
        from workbench.errors import PipelineError

        raise PipelineError(f"--workers {args.workers}: expected at least 1")
    print(f"sweep {args.sweep}: {len(sw.points)} points of {sw.pipeline.name} -> {out}", file=sys.stderr)
    res = run_sweep(
        sw, out, scheduler=args.scheduler, workers=args.workers, serial=args.serial, memory_limit=args.memory_limit,
        cache_dir=args.cache_dir, use_cache=not args.no_cache, progress=lambda m: print(m, file=sys.stderr, flush=True),
    )  # fmt: skip
    t = res.table
    bad = int((t["status"] != "ok").sum())
    print(f"{len(t)} points in {res.wall_s:.1f} s on {res.engine} ({res.workers} workers): {len(t) - bad} ok, {bad} failed; "
          f"{int(t['steps_computed'].sum())} steps computed, {int(t['steps_cached'].sum())} from the cache")  # fmt: skip
    print(f"wrote {res.out_dir / 'results.parquet'}, index.html, report.md, metrics.json")
    return 0 if not bad else 1


def _cmd_steps(args) -> int:
    import workbench.driver  # noqa: F401 - the steps installed
    from workbench.errors import PipelineError
    from workbench.pipeline.docs import step_reference
    from workbench.pipeline.registry import registry

    reg = registry()
    if args.name and args.name not in reg:
        import difflib

        close = difflib.get_close_matches(args.name, list(reg), n=1)
        raise PipelineError(f"no step function {args.name!r}" + (f" (did you mean {close[0]!r}?)" if close else "") + f"; steps: {', '.join(reg)}")
    print(step_reference([args.name] if args.name else None), end="")
    return 0
