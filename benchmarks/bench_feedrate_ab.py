"""The closed loop's compute against a baseline revision: this code and a git revision's, in turn.

This 2-core machine's speed drifts between runs of the same code by more than most changes of
the loop gain (±7 % and more over minutes), so a change is measured here as the ratio of its
compute to the baseline's in rounds that alternate the two: each round runs the comparison
(physics-based and DT-based, the seed's settings on reference machine v2, both scenarios, as
``bench_feedrate.py`` does) once with the baseline's code and once with this code, each in a
fresh process, and the figure is the median of the rounds' ratios. Also printed: whether the two
produce the same runs (every run's plan and encoder positions compared array by array).

Run:  python benchmarks/bench_feedrate_ab.py --baseline REV [--rounds 6]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import hashlib, json, sys, numpy as np
from workbench.feedrate.compare import run_comparison
from dataclasses import replace
from workbench.feedrate.settings import LIMITS
from workbench.machine import load_machine
from workbench.path.nurbs import butterfly
spec = load_machine(); path = butterfly()
models = {a: (np.asarray(spec.axes[a].nominal_num), np.asarray(spec.axes[a].nominal_den)) for a in "xy"}
limits = replace(LIMITS, e_max_mm=0.12)
out = {}
for sc in ("air", "machining"):
    omegas = [2 * np.pi * k * spec.cutting.spindle_rpm / 60.0 for k in spec.cutting.harmonics] if sc == "machining" else None
    try:  # a revision with the comparison's Contest (issue 39), or one before it
        from workbench.feedrate.compare import Contest
    except ImportError:
        Contest = None
    if Contest is None:
        c = run_comparison(path, spec, models, scenario=sc, limits=limits, omegas=omegas, methods=("physics", "dt"))
    else:
        g = {a: spec.nominal(a) for a in "xy"} if hasattr(spec, "nominal") else models  # the models' value type (issue 39), where it is
        c = run_comparison(Contest(path, spec, g, scenario=sc, omegas=omegas, methods=("physics", "dt")), limits=limits)
    for m in ("physics", "dt"):
        r = c.runs[m]
        h = hashlib.sha256(np.ascontiguousarray(r.p).tobytes() + np.ascontiguousarray(r.x_enc).tobytes()).hexdigest()
        out[f"{sc} {m}"] = {"compute_motion": r.compute_s / (r.p.size * spec.ts), "lp_median_ms": c.metrics[m]["lp_solve_ms"]["median"], "runs": h}
print(json.dumps(out))
"""


def baseline_tree(rev: str, into: Path) -> str:
    """The revision's ``workbench`` package unpacked into ``into`` (and this checkout's ``datasets``
    beside it, where the package finds the machine and the path); returns the full commit hash."""
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"], capture_output=True, text=True)
    if commit.returncode:
        sys.exit(f"--baseline {rev}: not a revision of {REPO.name} ({commit.stderr.strip()})")
    tar = subprocess.run(["git", "-C", str(REPO), "archive", commit.stdout.strip(), "workbench"], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(into, filter="data")
    (into / "datasets").symlink_to(REPO / "datasets", target_is_directory=True)
    return commit.stdout.strip()


def run_child(code_dir: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code_dir)}
    p = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    if p.returncode:
        sys.exit(f"a run with the code in {code_dir} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="the git revision to compare against (a commit, tag or branch)")
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        commit = baseline_tree(args.baseline, base)
        rounds = []
        for k in range(args.rounds):
            b, n = run_child(base), run_child(REPO)
            rounds.append((b, n))
            print(f"round {k + 1}: " + ", ".join(f"{key} {n[key]['compute_motion']:.4f} / {b[key]['compute_motion']:.4f}" for key in n), flush=True)
    print(f"\nthis code against {args.baseline} ({commit[:12]}), {args.rounds} rounds, each the baseline then this code in fresh processes:")
    print(f"  {'run':<22s}{'compute / motion':>18s}{'baseline':>10s}{'ratio (median, range)':>28s}   same runs")
    for key in rounds[0][1]:
        ratios = [n[key]["compute_motion"] / b[key]["compute_motion"] for b, n in rounds]
        new = np.median([n[key]["compute_motion"] for _, n in rounds])
        old = np.median([b[key]["compute_motion"] for b, _ in rounds])
        same = all(b[key]["runs"] == n[key]["runs"] for b, n in rounds)
        print(f"  {key:<22s}{new:18.4f}{old:10.4f}{np.median(ratios):14.3f} ({min(ratios):.3f}-{max(ratios):.3f})   {'yes' if same else 'no'}")
    for key in rounds[0][1]:
        lp_new = np.median([n[key]["lp_median_ms"] for _, n in rounds])
        lp_old = np.median([b[key]["lp_median_ms"] for b, _ in rounds])
        print(f"  {key:<22s} LP median {lp_new:.2f} ms against {lp_old:.2f} ms")


if __name__ == "__main__":
    main()
