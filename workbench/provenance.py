"""What every output records about how it was made: package versions, the git commit, the time.

``provenance()`` is cheap (no numerical import beyond what is already loaded is forced: versions
come from the installed distributions' metadata).
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
from functools import lru_cache
from importlib import metadata
from pathlib import Path

#: Distributions whose versions an output records.
PACKAGES = ("numpy", "scipy", "pandas", "control", "cvxpy", "highspy", "rerun-sdk", "mcap", "matplotlib")

_REPO = Path(__file__).resolve().parent.parent


def repo_path(path) -> str:
    """``path`` as outputs name it: relative to the workbench's checkout when inside it (so a
    committed report names no folder of the machine that wrote it), else absolute."""
    p = Path(path).resolve()
    try:
        return p.relative_to(_REPO).as_posix()
    except ValueError:
        return str(p)


def git_commit(repo: Path = _REPO) -> str:
    """``HEAD``'s commit of the workbench's checkout, with ``+dirty`` if tracked files changed; ``"unknown"`` outside git."""
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    out = {"python": platform.python_version()}
    from workbench import __version__

    out["feedrate-twin-workbench"] = __version__
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


#: the tested environment's exact versions (issue 23)
CONSTRAINTS = _REPO / "constraints.txt"


def environment(constraints: Path = CONSTRAINTS) -> dict:
    """The tested environment against the installed one: ``{"constraints": file, "sha256",
    "pinned": n, "differs": {name: "installed X, pinned Y"}, "not_installed": [names]}``
    (``differs`` empty: the versions CI tests; ``not_installed``: pinned but absent, e.g. the test
    extras); ``{"constraints": None}`` where the file is missing (an install outside the checkout)."""
    import hashlib

    if not constraints.is_file():
        return {"constraints": None}
    text = constraints.read_text()
    pins = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = (x.strip() for x in line.split("==", 1))
            pins[name] = version
    differs, missing = {}, []
    for name, version in pins.items():
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            missing.append(name)  # e.g. the test extras in an environment that only runs
            continue
        if have != version:
            differs[name] = f"installed {have}, pinned {version}"
    return {"constraints": repo_path(constraints), "sha256": hashlib.sha256(text.encode()).hexdigest(), "pinned": len(pins), "differs": differs, "not_installed": missing}


#: the instruction-set flags that pick BLAS kernels and numpy's SIMD paths (issue 38)
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "amx_tile")


@lru_cache(maxsize=1)
def cpu_description() -> str:
    """The CPU model, its SIMD flags, and what this environment's numpy runs on it: the OpenBLAS
    kernel type (``OPENBLAS_CORETYPE`` when set) and numpy's dispatched SIMD targets.

    Figures that move in the last bits differ between machines by these, not by the core count."""
    model, flags = "unknown model", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown model":
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        model = platform.processor() or model
    have = [f for f in SIMD_FLAGS if f in flags]
    lacks = [f for f in ("avx2", "avx512f") if flags and f not in flags]
    probe = (
        "import numpy, threadpoolctl, json; from numpy._core._multiarray_umath import __cpu_dispatch__ as d, __cpu_features__ as f;"
        "b=[i for i in threadpoolctl.threadpool_info() if i.get('user_api')=='blas'];"
        "print(json.dumps({'blas': [(i.get('internal_api'), i.get('version'), i.get('architecture')) for i in b], 'simd': [k for k in d if f.get(k)]}))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)  # another process: provenance imports no numerical package
    runs = "numpy probe failed"
    if out.returncode == 0:
        import json

        info = json.loads(out.stdout)
        blas = ", ".join(f"{api} {ver} {arch} kernels" for api, ver, arch in info["blas"]) or "no BLAS found"
        runs = f"{blas}; numpy SIMD {' '.join(info['simd']) or 'baseline only'}"
    env = " ".join(f"{k}={os.environ[k]}" for k in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS") if k in os.environ)
    return f"{model}; flags {' '.join(have) or 'none of ' + '/'.join(SIMD_FLAGS)}" + (f" (no {' '.join(lacks)})" if lacks else "") + f"; {runs}" + (f"; {env}" if env else "")


def provenance() -> dict:
    """``{"created_utc", "git_commit", "versions", "environment", "cpu"}`` for an output's header
    (``cpu``: :func:`cpu_description`, what decides the last bits of its figures)."""
    return {
        "created_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "git_commit": git_commit(),
        "versions": package_versions(),
        "environment": environment(),
        "cpu": cpu_description(),
    }
