"""The example datasets of ``datasets/``: how each is generated, and ``datasets/catalog.toml``.

Every example log is simulated on the reference machine, deterministically (fixed seeds), by
``workbench datasets build``; ``workbench datasets check`` verifies the files against the catalog.
The catalog records each file's size and sha256, and a **content hash** (sha256 of the metadata
and of the arrays, independent of the MCAP/zstd library versions that wrote the bytes). The
hashes say the committed files are intact; whether the generator still makes them is checked by
:func:`diff_runs` on the decoded arrays within :data:`REGEN_ATOL` (the simulation's last bits
differ between machines, which no hash of floats can tolerate).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.errors import WorkbenchError
from workbench.feedrate.settings import BUTTERFLY_EXAMPLE_FEED
from workbench.files import atomic_outputs, sha256_file
from workbench.ingest.schema import RunLog

DATASETS_DIR = Path(__file__).resolve().parents[1] / "datasets"
CATALOG = "catalog.toml"
MAX_BYTES = 5 * 1024 * 1024

TOOL = "flat end mill, 3.175 mm, 2 flutes"


class CatalogError(WorkbenchError, ValueError):
    """``datasets/`` does not match its catalog."""


@dataclass(frozen=True)
class Example:
    name: str
    file: str
    encoding: str
    what: str
    make: Callable[[], RunLog]


def content_hash(run: RunLog) -> str:
    """sha256 of a run's metadata and arrays (little-endian float64), in schema order."""
    h = hashlib.sha256()
    h.update(json.dumps(run.meta.to_strings(), sort_keys=True).encode())
    streams = [("t_s", run.t_s), *run.controller_columns().items()]
    if run.has_accel:
        streams += [("t_dev_s", run.accel_t_dev_s), *run.accel_columns().items()]
    for name, arr in streams:
        h.update(name.encode())
        h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
    return h.hexdigest()


#: how far a regenerated example may drift from the committed one: last-bit floating-point
#: differences between machines (BLAS, libm) reach about 1e-13 mm on the commands; anything a
#: user could see (a changed sample, a µm of the encoders) is many orders above this
REGEN_ATOL = 1e-9


def _same_numbers(x: str | None, y: str | None, atol: float) -> bool:
    """Two metadata values that are numbers, or JSON lists of numbers, equal within ``atol`` relative
    to their size (the simulation's truths, e.g. ``truth_num``, are computed through BLAS and differ
    in their last bits between CPUs: 1e-11 relative measured on ``truth_static_gain``, a sum that
    cancels, on an AMD EPYC against the committed logs; 5e-14 on ``truth_num``). Text compares exactly."""
    if x is None or y is None:
        return False
    try:
        vx, vy = json.loads(x), json.loads(y)
    except ValueError:
        return False
    vx, vy = (vx if isinstance(vx, list) else [vx]), (vy if isinstance(vy, list) else [vy])
    if len(vx) != len(vy) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vx + vy):
        return False
    return all(abs(p - q) <= atol * max(1.0, abs(q)) for p, q in zip(vx, vy))


def diff_runs(a: RunLog, b: RunLog, *, atol: float = REGEN_ATOL) -> list[str]:
    """What differs between two runs beyond ``atol`` (internal units): metadata exactly, then every
    stream sample by sample. Empty list: the same run up to floating-point drift."""
    out = []
    ma, mb = a.meta.to_strings(), b.meta.to_strings()
    keys = sorted(k for k in set(ma) | set(mb) if ma.get(k) != mb.get(k) and not _same_numbers(ma.get(k), mb.get(k), atol))
    if keys:
        out.append(f"metadata differs: {', '.join(keys)}")
    sa = {"t_s": a.t_s, **a.controller_columns(), **({"t_dev_s": a.accel_t_dev_s, **a.accel_columns()} if a.has_accel else {})}
    sb = {"t_s": b.t_s, **b.controller_columns(), **({"t_dev_s": b.accel_t_dev_s, **b.accel_columns()} if b.has_accel else {})}
    if set(sa) != set(sb):
        out.append(f"streams differ: {sorted(set(sa) ^ set(sb))}")
    for k in sorted(set(sa) & set(sb)):
        x, y = np.asarray(sa[k], dtype=float), np.asarray(sb[k], dtype=float)
        if x.shape != y.shape:
            out.append(f"{k}: {x.size} samples against {y.size}")
            continue
        d = np.abs(x - y)
        if d.size and not (d.max() <= atol):
            i = int(np.nanargmax(d)) if np.isfinite(d).any() else 0
            out.append(f"{k}: {int((~(d <= atol)).sum())} samples differ by more than {atol:g} (max {d.max():.3g} at sample {i})")
    return out


def _frf(axis: str) -> Callable[[], RunLog]:
    def make() -> RunLog:
        from workbench.ingest.simulated import simulated_frf_log
        from workbench.machine import load_machine

        spec = load_machine()
        return simulated_frf_log(spec, axis, seed=0, name=f"frf:{axis}", description=f"swept-sine FRF test of axis {axis} ([frf_test] of the machine file)")

    return make


def butterfly_run(spec, *, scenario: str, seed: int, feed: dict, parts=None):
    """The butterfly toolpath at a curvature-limited trapezoidal feed (``feed``: ``v_max_mm_s``,
    ``a_max_mm_s2``, ``a_lat_mm_s2``, as :data:`~workbench.feedrate.settings.BUTTERFLY_EXAMPLE_FEED`)
    run on the simulated machine ``spec`` (command = desired): ``(path, profile, simulated run, run log)``.
    The catalogue's butterfly examples and ``workbench simulate butterfly`` are this run."""
    from workbench.feedrate import curvature_limited
    from workbench.feedrate.settings import LIMITS
    from workbench.ingest.io import from_simulated
    from workbench.machine import simulate_run
    from workbench.path.nurbs import butterfly

    path = butterfly()
    prof = curvature_limited(path, ts=spec.ts, **feed)
    sim = simulate_run(spec, prof.x_d, parts=parts, scenario=scenario, seed=seed)
    log = from_simulated(
        sim,
        desired_mm=prof.x_d,
        test="butterfly",
        tool=TOOL,
        tolerance_mm=LIMITS.tolerance_mm,
        description=(
            f"butterfly toolpath, {'air cutting' if scenario == 'air' else 'machining'}, curvature-limited trapezoidal feed "
            f"(V {feed['v_max_mm_s']:g} mm/s, A {feed['a_max_mm_s2'] / 1e3:g} m/s2); command = desired (no pre-compensation)"
        ),
        extra={"feed_" + k: repr(v) for k, v in feed.items()},
    )
    return path, prof, sim, log


def _butterfly(scenario: str) -> Callable[[], RunLog]:
    def make() -> RunLog:
        from workbench.machine import load_machine

        return butterfly_run(load_machine(), scenario=scenario, seed=1 if scenario == "air" else 2, feed=BUTTERFLY_EXAMPLE_FEED)[3]

    return make


EXAMPLES = (
    Example("frf_x", "frf_x.mcap", "block", "FRF test of x (60 s log chirp 2-200 Hz, 1 m/s2), y at rest; full reference machine", _frf("x")),
    Example("frf_y", "frf_y.mcap", "block", "FRF test of y, x at rest; full reference machine", _frf("y")),
    Example("butterfly_air", "butterfly_air.mcap", "sample", "butterfly path, air cutting, conservative curvature-limited feed", _butterfly("air")),
    Example(
        "butterfly_machining", "butterfly_machining.mcap", "sample", "butterfly path, machining (7000 rpm), same feed", _butterfly("machining")
    ),
)


def build(out_dir: str | os.PathLike = DATASETS_DIR, *, progress: Callable[[str], None] | None = None) -> list[dict]:
    """Regenerate every example log into ``out_dir`` and write its ``catalog.toml``. Returns the entries."""
    import mcap
    import zstandard

    from workbench import __version__
    from workbench.ingest.mcap_io import write_mcap

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for ex in EXAMPLES:
        run = ex.make()
        path = out / ex.file
        write_mcap(run, path, encoding=ex.encoding)
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise CatalogError(f"{path}: {size / 1e6:.2f} MB, above the {MAX_BYTES / 1e6:.1f} MB limit of example logs")
        entries.append(
            {
                "name": ex.name,
                "file": ex.file,
                "encoding": ex.encoding,
                "what": ex.what,
                "duration_s": run.duration_s,
                "bytes": size,
                "sha256": sha256_file(path),
                "content_sha256": content_hash(run),
            }
        )
        if progress:
            progress(f"{ex.file}: {run.duration_s:g} s, {size / 1e6:.2f} MB, {ex.encoding} encoding")
    header = {
        "generator": f"workbench datasets build (feedrate-twin-workbench {__version__})",
        "mcap_version": getattr(mcap, "__version__", "unknown"),
        "zstandard_version": zstandard.__version__,
        "machine": "machines/reference_machine.toml",
    }
    _write_catalog(out / CATALOG, header, entries)
    return entries


def _toml_value(v) -> str:
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _write_catalog(path: Path, header: dict, entries: list[dict]) -> None:
    lines = ["# Example run logs of datasets/, simulated on the reference machine.", "# Regenerate: workbench datasets build   Verify: workbench datasets check", ""]
    lines += [f"{k} = {_toml_value(v)}" for k, v in header.items()]
    for e in entries:
        lines += ["", "[[dataset]]"] + [f"{k} = {_toml_value(v)}" for k, v in e.items()]
    with atomic_outputs(path) as (tmp,):
        tmp.write_text("\n".join(lines) + "\n")


def load_catalog(dir_: str | os.PathLike = DATASETS_DIR) -> dict:
    path = Path(dir_) / CATALOG
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CatalogError(f"{path}: no catalog (run: workbench datasets build)") from None


def check(dir_: str | os.PathLike = DATASETS_DIR, *, content: bool = True) -> list[str]:
    """Problems found comparing ``dir_`` with its catalog (empty list: all good).

    Checks size and sha256 of each file; with ``content`` also reads each log and compares the
    content hash (what matters when another mcap/zstd version re-encoded the same data).
    """
    from workbench.ingest.io import read_run

    cat = load_catalog(dir_)
    problems = []
    for e in cat.get("dataset", []):
        path = Path(dir_) / e["file"]
        if not path.exists():
            problems.append(f"{path}: missing")
            continue
        if path.stat().st_size != e["bytes"]:
            problems.append(f"{path}: {path.stat().st_size} bytes, catalog says {e['bytes']}")
        if sha256_file(path) != e["sha256"]:
            problems.append(f"{path}: sha256 differs from the catalog")
        if content and content_hash(read_run(path)) != e["content_sha256"]:
            problems.append(f"{path}: content differs from the catalog")
    return problems
