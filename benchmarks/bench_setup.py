"""The README's two set-up commands on a fresh clone, timed (issue 23): what a new user waits for.

Clones the repository's HEAD into a temporary folder, then runs, as the README writes them, with an
empty step cache:

1. ``python3 -m venv .venv && .venv/bin/pip install -c constraints.txt -e .`` and the main job
   ``.venv/bin/workbench run pipelines/paper.toml`` (``--report-out DIR``: with ``--out DIR``, and the
   folder copied back into this repository, e.g. ``reports/committed/paper`` to refresh the committed
   report from a fresh clone);
2. ``.venv/bin/pip install -c constraints.txt -e '.[test]'`` and ``.venv/bin/python -m pytest -q``
   (in a second fresh virtual environment, as on a fresh machine).

Printed: each phase's wall time, the tests' summary line, and whether the main job left the clone's
tracked files unchanged. Run on a quiet machine.

Run:  python benchmarks/bench_setup.py [--skip-tests | --skip-main] [--report-out DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed(cmd: str, cwd: Path, env: dict) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        raise SystemExit(f"error: `{cmd}` exited with {proc.returncode} after {wall:.0f} s")
    return wall, proc.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-tests", action="store_true", help="only the first command (install and the main job)")
    ap.add_argument("--skip-main", action="store_true", help="only the second command (install and the tests)")
    ap.add_argument("--report-out", help="copy the main job's report folder here (relative to this repository)")
    args = ap.parse_args()

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="fresh_") as tmp:
        tmp = Path(tmp)
        clone = tmp / "clone"
        subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
        env = {**os.environ, "WORKBENCH_CACHE_DIR": str(tmp / "cache")}
        env.pop("VIRTUAL_ENV", None)
        print(f"fresh clone of {commit[:12]}, empty step cache, {os.cpu_count()} CPUs")
        if not args.skip_main:
            main_job(clone, env, args)
        if not args.skip_tests:
            t_inst, _ = timed("rm -rf .venv && python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e '.[test]'", clone, env)
            t_tests, out = timed(".venv/bin/python -m pytest -q -p no:cacheprovider", clone, env)
            summary = [ln for ln in out.splitlines() if " passed" in ln][-1:]
            print("tests: python3 -m venv .venv && .venv/bin/pip install -c constraints.txt -e '.[test]' && .venv/bin/python -m pytest -q")
            print(f"  install {t_inst:.0f} s, tests {t_tests:.0f} s ({summary[0].strip('= ') if summary else '?'}), in all {t_inst + t_tests:.0f} s ({(t_inst + t_tests) / 60:.1f} min)")


def main_job(clone: Path, env: dict, args) -> None:
    """The first README command on the clone, timed; its report copied back if asked."""
    t_venv, _ = timed("python3 -m venv .venv && .venv/bin/pip install -q -c constraints.txt -e .", clone, env)
    out_opt = f" --out {args.report_out}" if args.report_out else ""
    t_job, out = timed(f".venv/bin/workbench run pipelines/paper.toml{out_opt}", clone, env)
    steps = next((ln.split(" (")[0] for ln in out.splitlines() if " steps computed" in ln), "?")
    print(f"main job: python3 -m venv .venv && .venv/bin/pip install -c constraints.txt -e . && .venv/bin/workbench run pipelines/paper.toml{out_opt}")
    print(f"  install {t_venv:.0f} s, main job {t_job:.0f} s ({steps.strip()}), in all {t_venv + t_job:.0f} s ({(t_venv + t_job) / 60:.1f} min)")
    if args.report_out:  # written over the committed report, as asked: copied back
        dest = REPO / args.report_out
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(clone / args.report_out, dest)
        print(f"  report copied to {args.report_out}")
    else:
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=clone, capture_output=True, text=True).stdout.strip()
        print(f"  tracked files after the run: {'unchanged' if not dirty else 'CHANGED: ' + dirty.replace(chr(10), '; ')}")


if __name__ == "__main__":
    main()
