"""Run a benchmark and keep its output as the record the README quotes (issue 23).

``python benchmarks/record.py [--as NAME] bench_ingest [ARGS...]`` runs ``python
benchmarks/bench_ingest.py ARGS`` in this environment and writes what it printed to
``benchmarks/results/bench_ingest.txt`` (or ``NAME.txt``)
(atomically, only if it succeeded), under a header with the command, the git commit, the date,
the machine (CPUs, Python, platform) and the wall time. The README's measured figures come from
these files: each paragraph that quotes one is preceded by ``<!-- figures: benchmarks/results/NAME.txt -->``
and ``tests/test_repo.py`` fails when one of its numbers is not in the file (numbers that are
settings, not results, are listed in the marker: ``<!-- figures: FILE; settings: 1 60 -->``).

Run on a quiet machine (nothing else running): the figures are timings.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout: its workbench

from workbench.provenance import cpu_description  # noqa: E402
RESULTS = REPO / "benchmarks" / "results"


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__)
        return 0 if len(sys.argv) >= 2 else 2
    argv = sys.argv[1:]
    record_as = None
    if argv[0] == "--as":  # a second record of one benchmark (other arguments): --as NAME BENCHMARK ARGS
        record_as, argv = argv[1], argv[2:]
    name = argv[0].removesuffix(".py").removeprefix("benchmarks/")
    script = REPO / "benchmarks" / f"{name}.py"
    if not script.is_file():
        print(f"error: {script.relative_to(REPO)}: no such benchmark", file=sys.stderr)
        return 2
    args = argv[1:]
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip() or "unknown"
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True, text=True).stdout.rstrip("\n")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(script.relative_to(REPO)), *args], cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-4000:])
        print(f"error: {script.relative_to(REPO)} exited with {proc.returncode}; nothing recorded", file=sys.stderr)
        return 2
    head = [
        f"# command: python {script.relative_to(REPO)} {' '.join(args)}".rstrip(),
        f"# commit: {commit}" + (f" (with uncommitted changes to {', '.join(sorted(ln[3:] for ln in dirty.splitlines() if ln.strip()))})" if dirty.strip() else ""),
        f"# date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"# machine: {os.cpu_count()} CPUs, Python {platform.python_version()}, {platform.platform()}",
        f"# cpu: {cpu_description()}",
        f"# wall time: {wall:.0f} s",
        "",
    ]
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"{record_as or name}.txt"
    tmp = out.with_suffix(".txt.tmp")
    tmp.write_text("\n".join(head) + proc.stdout.replace(f"{REPO}/", "").replace(str(REPO), "."))  # paths relative to the repository
    os.replace(tmp, out)
    sys.stdout.write(proc.stdout)
    print(f"recorded {out.relative_to(REPO)} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
