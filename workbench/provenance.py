"""What every output records about how it was made: package versions, the git commit, the time.

``provenance()`` is cheap (no numerical import beyond what is already loaded is forced: versions
come from the installed distributions' metadata).
"""

from __future__ import annotations

import datetime as _dt
import platform
import subprocess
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


def provenance() -> dict:
    """``{"created_utc", "git_commit", "versions", "environment"}`` for an output's header."""
    return {
        "created_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "git_commit": git_commit(),
        "versions": package_versions(),
        "environment": environment(),
    }
