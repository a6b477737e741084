"""``workbench datasets build | check``: the example logs of ``datasets/`` and their catalogue."""

from __future__ import annotations

import sys


def add_parsers(sub) -> None:
    """``datasets build`` and ``datasets check``."""
    datasets = sub.add_parser("datasets", help="the example logs of datasets/ and their catalog")
    dsub = datasets.add_subparsers(dest="datasets_command", metavar="SUBCOMMAND")
    dbuild = dsub.add_parser("build", help="regenerate the example logs and datasets/catalog.toml (deterministic)")
    dbuild.add_argument("--out", metavar="DIR", help="directory (default: the repository's datasets/)")
    dbuild.set_defaults(func=_cmd_datasets_build)
    dcheck = dsub.add_parser("check", help="verify the example logs against datasets/catalog.toml")
    dcheck.add_argument("--dir", metavar="DIR", help="directory (default: the repository's datasets/)")
    dcheck.set_defaults(func=_cmd_datasets_check)


def _cmd_datasets_build(args) -> int:
    import time

    from workbench.catalog import DATASETS_DIR, build

    t0 = time.perf_counter()
    out = args.out or DATASETS_DIR
    print(f"building the example logs into {out}")
    build(out, progress=lambda msg: print("  " + msg))
    print(f"wrote {out}/catalog.toml in {time.perf_counter() - t0:.1f} s")
    return 0


def _cmd_datasets_check(args) -> int:
    from workbench.catalog import DATASETS_DIR, check, load_catalog

    d = args.dir or DATASETS_DIR
    problems = check(d)
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    if problems:
        print(f"error: {len(problems)} problem{'s' if len(problems) > 1 else ''}; regenerate with: workbench datasets build", file=sys.stderr)
        return 1
    print(f"{d}: {len(load_catalog(d).get('dataset', []))} example logs match catalog.toml")
    return 0
