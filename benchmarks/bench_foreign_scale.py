"""Scale of the foreign-log path (issue 36): a 1 GB table another tool wrote, and an hour of a 1.6 kHz accelerometer.

Targets (from the issue), measured as they are:

1. A foreign CSV of about 1 GB, profile mapping included, read at >= 0.5x the rate of
   ``pyarrow.csv.read_csv`` alone. Two files, generated here (seeded numpy) in a temporary folder:

   - narrow: a Klipper raw accelerometer dump ``#time,accel_x,accel_y,accel_z``, numbers printed
     ``%.6f`` as Klipper prints them (time with jitter, accelerations quantized to a step, gravity);
   - wide: a CNC controller trace like ``datasets/real/cnc`` (its 48 column names, numbers printed
     ``%.2E`` as that data set is, and the text column ``Machining_Process``).

   In the same process, in alternating rounds (A B A B ...): ``pyarrow.csv.read_csv(path)`` alone
   (its defaults) against ``workbench.ingest.foreign.read_foreign(path)`` (reading the file's bytes,
   the profile's detection from the content, the sha256 of the bytes, the parse and the mapping
   through the profile). Rate = file size / wall time (MB = 10^6 bytes); the ratio
   ``t(read_csv) / t(read_foreign)`` is taken round by round and its median reported. The memory
   peak (max RSS of a fresh process doing one read, imports included) is measured once per reader.

2. ``inspect`` plus ``spectrum`` of an hour of a 1.6 kHz three-axis accelerometer in <= 10 s: an
   hour at 1600 Hz (5.76 M rows) in Klipper's raw format (time stamps with 0.3 % RMS jitter and a
   20 ppm clock drift, two resonances excited by noise, gravity on a tilted z, quantization to
   Klipper's ADXL345 step of 19.14258 mm/s²). ``workbench inspect FILE`` and ``workbench spectrum
   FILE --no-files`` are timed as whole commands (start-up included), alternating, and the median
   of their per-round sum is held to the target; then the parts in-process (``read_foreign``,
   ``inspect_doc``, ``analyse_spectrum``) so that a miss can be explained.

Every figure is a median over rounds (2 cores, a noisy machine: single runs are not quoted).

Run:     python benchmarks/bench_foreign_scale.py [--gb 1.0] [--rounds 5] [--runs 5] [--minutes 60]
Record:  python benchmarks/record.py bench_foreign_scale
"""

from __future__ import annotations

import argparse
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CNC_SAMPLE = REPO / "datasets" / "real" / "cnc" / "experiment_01.csv"
KLIPPER_STEP = 19.14258  # mm/s², the step of the real Klipper recordings (datasets/real/klipper)
G = 9806.65  # mm/s²


# ----------------------------------------------------------------------------------------------
# text formatting, vectorized (pyarrow compute): the same text numpy.savetxt would write, fast
def _fixed(v: np.ndarray, decimals: int):
    """``%.{decimals}f`` of each value, as a pyarrow string array."""
    import pyarrow as pa
    import pyarrow.compute as pc

    n = np.rint(v * 10.0**decimals).astype(np.int64)
    a = np.abs(n)
    sign = pa.array(np.where(n < 0, "-", ""))
    ip = pc.cast(pa.array(a // 10**decimals), pa.string())
    fp = pc.utf8_lpad(pc.cast(pa.array(a % 10**decimals), pa.string()), decimals, "0")
    return pc.binary_join_element_wise(sign, ip, ".", fp, "")


def _sci(v: np.ndarray, digits: int = 2):
    """``%.{digits}E`` of each value (e.g. ``-1.42E-06``), as a pyarrow string array."""
    import pyarrow as pa
    import pyarrow.compute as pc

    a = np.abs(v)
    nz = a > 0
    e = np.zeros(v.size, dtype=np.int64)
    e[nz] = np.floor(np.log10(a[nz])).astype(np.int64)
    m = np.rint(a / 10.0**e * 10**digits).astype(np.int64)
    over = m >= 10 ** (digits + 1)
    m[over] //= 10
    e[over] += 1
    m[~nz], e[~nz] = 0, 0
    sign = pa.array(np.where((v < 0) & (m > 0), "-", ""))
    ip = pc.cast(pa.array(m // 10**digits), pa.string())
    fp = pc.utf8_lpad(pc.cast(pa.array(m % 10**digits), pa.string()), digits, "0")
    es = pa.array(np.where(e < 0, "E-", "E+"))
    ex = pc.utf8_lpad(pc.cast(pa.array(np.abs(e)), pa.string()), 2, "0")
    return pc.binary_join_element_wise(sign, ip, ".", fp, es, ex, "")


def _write_rows(f, columns) -> int:
    """Write the rows of the string arrays ``columns`` (comma-separated, one line each); bytes written."""
    import pyarrow.compute as pc

    rows = pc.binary_join_element_wise(*columns, ",")
    lines = pc.binary_join_element_wise(rows, "\n", "")
    offsets = np.frombuffer(lines.buffers()[1], dtype=np.int32, count=len(lines) + 1, offset=lines.offset * 4)
    data = memoryview(lines.buffers()[2])[offsets[0] : offsets[-1]]
    f.write(data)
    return len(data)


# ----------------------------------------------------------------------------------------------
# generated logs (seeded)
def accel_signal(rng, n: int, rate: float, t_start: float):
    """Klipper-like raw accelerometer: (t, ax, ay, az) in s and mm/s²."""
    from scipy.signal import iirpeak, lfilter

    k = np.arange(n, dtype=np.float64)
    jitter = 0.003 * rng.standard_normal(n)  # RMS jitter of the stamps, relative to the period
    t = t_start + (k * (1 + 20e-6) + jitter) / rate
    out = []
    for axis, (f1, f2, tilt) in enumerate(((42.0, 118.0, 0.02), (57.0, 131.0, -0.03), (0.0, 0.0, 0.0))):
        noise = rng.standard_normal(n)
        v = 150.0 * noise  # broadband (sensor noise and the printer's motion)
        for f0, amp in ((f1, 2500.0), (f2, 900.0)):
            if f0:
                b, a = iirpeak(f0, 12.0, fs=rate)
                v += amp * lfilter(b, a, rng.standard_normal(n))
        v += G * (tilt if axis < 2 else -np.sqrt(1 - 0.02**2 - 0.03**2))
        out.append(np.round(v / KLIPPER_STEP) * KLIPPER_STEP)
    return t, out


def write_klipper(path: Path, rows: int, rate: float, seed: int, chunk: int = 2_000_000) -> int:
    """A Klipper raw accelerometer CSV of ``rows`` samples at ``rate`` Hz (``%.6f``, its header)."""
    rng = np.random.default_rng(seed)
    size = 0
    with open(path, "wb") as f:
        head = b"#time,accel_x,accel_y,accel_z\n"
        f.write(head)
        size += len(head)
        t_start = 12711.115098
        for i0 in range(0, rows, chunk):
            n = min(chunk, rows - i0)
            t, acc = accel_signal(rng, n, rate, t_start + i0 * (1 + 20e-6) / rate)
            size += _write_rows(f, [_fixed(t, 6)] + [_fixed(v, 6) for v in acc])
    return size


def write_cnc(path: Path, target_bytes: int, seed: int, chunk: int = 200_000) -> tuple[int, int]:
    """A CNC trace like the SMART lab's (its header, ``%.2E`` numbers, the process label) of about
    ``target_bytes``; returns (bytes, rows)."""
    import pyarrow as pa

    header = CNC_SAMPLE.open(encoding="utf-8").readline().strip().split(",")
    assert header[-1] == "Machining_Process" and len(header) == 48
    labels = np.array(["Starting", "Prep", "Layer 1 Up", "Layer 1 Down", "Layer 2 Up", "Layer 2 Down", "Layer 3 Up", "Layer 3 Down", "Repositioning", "end"])
    rng = np.random.default_rng(seed)
    size, rows, k0 = 0, 0, 0
    with open(path, "wb") as f:
        line = (",".join(header) + "\n").encode()
        f.write(line)
        size += len(line)
        while size < target_bytes:
            n = chunk
            k = np.arange(k0, k0 + n, dtype=np.float64)
            cols = []
            for name in header[:-1]:
                axis = name[0]
                phase = {"X": 0.0, "Y": 1.3, "Z": 2.1, "S": 0.4, "M": 0.0}[axis]
                if name.endswith("Position"):
                    base = {"X": 160.0, "Y": 100.0, "Z": 40.0, "S": -360.0}[axis] + 30.0 * np.sin(2 * np.pi * k / 900.0 + phase)
                    v = base + (0.02 * rng.standard_normal(n) if "Actual" in name else 0.0)
                elif name == "M1_CURRENT_PROGRAM_NUMBER":
                    v = np.full(n, 12.0)
                elif name == "M1_sequence_number":
                    v = np.floor(k / 300.0) % 200
                elif name == "M1_CURRENT_FEEDRATE":
                    v = np.where((k // 3000) % 4 == 0, 50.0, 6.0)
                else:
                    v = rng.standard_normal(n) * 10.0 ** rng.integers(-3, 3) + (rng.random() < 0.5) * 300.0
                    v[rng.random(n) < 0.1] = 0.0
                cols.append(_sci(v))
            cols.append(pa.array(labels[(k // 500).astype(np.int64) % labels.size]))
            size += _write_rows(f, cols)
            rows += n
            k0 += n
    return size, rows


# ----------------------------------------------------------------------------------------------
def read_csv_alone(path):
    import pyarrow.csv as pcsv

    return pcsv.read_csv(path)


def read_foreign(path):
    from workbench.ingest.foreign import read_foreign as rf

    return rf(path)


def peak_rss_mb(reader: str, path: Path) -> float:
    """Peak RSS (MB, VmHWM) of a fresh process that imports the reader and does one read. (VmHWM, not
    ru_maxrss: a child's ru_maxrss starts at its parent's RSS, and this process holds the files.)"""
    code = (
        "import sys; sys.path.insert(0, sys.argv[3]); import benchmarks.bench_foreign_scale as b; getattr(b, sys.argv[1])(sys.argv[2]); "
        "print(next(ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM')))"
    )
    out = subprocess.run([sys.executable, "-c", code, reader, str(path), str(REPO)], capture_output=True, text=True, check=True, cwd=REPO)
    return int(out.stdout.split()[-1]) / 1024


def bench_read(name: str, path: Path, rounds: int) -> dict:
    size = path.stat().st_size
    t_pa, t_fr, ratio = [], [], []
    read_csv_alone(path), read_foreign(path)  # warm-up: the page cache holds the file for both
    for _ in range(rounds):
        t0 = time.perf_counter()
        table = read_csv_alone(path)
        a = time.perf_counter() - t0
        rows = table.num_rows
        del table
        t0 = time.perf_counter()
        log = read_foreign(path)
        b = time.perf_counter() - t0
        assert log.rows == rows, (log.rows, rows)
        prof, n_ch, n_kept = log.profile.name, len(log.channels), len(log.kept)
        del log
        t_pa.append(a), t_fr.append(b), ratio.append(a / b)
    med_pa, med_fr = statistics.median(t_pa), statistics.median(t_fr)
    print(f"\n{name}: {path.name}, {size / 1e6:.1f} MB, {rows:,} rows; profile {prof} (detected), {n_ch} channels mapped, {n_kept} kept")
    print(f"  pyarrow.csv.read_csv alone  median {med_pa:6.2f} s  ({min(t_pa):.2f} .. {max(t_pa):.2f})  {size / 1e6 / med_pa:6.1f} MB/s")
    print(f"  read_foreign (all of it)    median {med_fr:6.2f} s  ({min(t_fr):.2f} .. {max(t_fr):.2f})  {size / 1e6 / med_fr:6.1f} MB/s")
    r = statistics.median(ratio)
    print(f"  rate ratio read_foreign / read_csv, median of {rounds} paired rounds: {r:.2f}x  ({min(ratio):.2f} .. {max(ratio):.2f})")
    m_pa, m_fr = peak_rss_mb("read_csv_alone", path), peak_rss_mb("read_foreign", path)
    print(f"  memory peak (max RSS of one read in a fresh process): read_csv {m_pa:,.0f} MB, read_foreign {m_fr:,.0f} MB ({m_fr / (size / 1e6):.1f}x the file)")
    print(f"  target >= 0.5x: {'met' if r >= 0.5 else 'NOT met'} ({r:.2f}x)")
    return {"ratio": r}


# A small launcher starts each command and reports its wall time and its own peak RSS: started from
# this (large) process directly, a command's ru_maxrss would start at this process's RSS.
LAUNCHER = (
    "import os, subprocess, sys, time\n"
    "t0 = time.perf_counter()\n"
    "p = subprocess.Popen(sys.argv[1:], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)\n"
    "err = p.stderr.read()\n"
    "_, status, usage = os.wait4(p.pid, 0)\n"
    "wall = time.perf_counter() - t0\n"
    "p.returncode = os.waitstatus_to_exitcode(status)\n"
    "print(wall, usage.ru_maxrss, p.returncode)\n"
    "sys.stdout.flush(); sys.stderr.buffer.write(err[-2000:])\n"
)


def run_command(argv) -> tuple[float, float]:
    """Wall s (from its start to its exit) and peak RSS MB of one whole command (its output thrown away)."""
    out = subprocess.run([sys.executable, "-c", LAUNCHER, *argv], capture_output=True, text=True, cwd=REPO)
    wall, rss_kb, rc = out.stdout.split()
    if int(rc) != 0:
        sys.exit(f"error: {' '.join(argv)} exited with {rc}: {out.stderr}")
    return float(wall), int(rss_kb) / 1024


def bench_hour(path: Path, rows: int, runs: int, limit_s: float = 10.0) -> None:
    from workbench.identify.real_logs import analyse_spectrum, inspect_doc

    size = path.stat().st_size
    exe = shutil.which("workbench", path=str(Path(sys.executable).parent)) or "workbench"
    cmds = {"inspect": [exe, "inspect", str(path)], "spectrum": [exe, "spectrum", str(path), "--no-files"]}
    print(f"\nhour of a 1.6 kHz accelerometer: {path.name}, {rows:,} rows, {size / 1e6:.1f} MB")
    for argv in cmds.values():
        run_command(argv)  # warm-up
    walls = {k: [] for k in cmds}
    peaks = {k: [] for k in cmds}
    for _ in range(runs):
        for k, argv in cmds.items():
            w, m = run_command(argv)
            walls[k].append(w), peaks[k].append(m)
    total = [a + b for a, b in zip(walls["inspect"], walls["spectrum"])]
    print(f"  whole commands, {runs} alternating rounds (start-up included):")
    for k, argv in cmds.items():
        w = walls[k]
        print(f"    workbench {' '.join(argv[1:]).replace(str(path), 'FILE'):<26} median {statistics.median(w):6.2f} s  ({min(w):.2f} .. {max(w):.2f}); peak RSS {statistics.median(peaks[k]):,.0f} MB")
    med = statistics.median(total)
    print(f"    inspect + spectrum                  median {med:6.2f} s  ({min(total):.2f} .. {max(total):.2f})")
    t_start = min(run_command([sys.executable, "-c", "import workbench.cli"])[0] for _ in range(3))
    print(f"    (python start-up and `import workbench.cli` alone: {t_start:.2f} s, best of 3)")
    print(f"  target <= {limit_s:g} s: {'met' if med <= limit_s else 'NOT met'} ({med:.2f} s)")

    parts = {"read_foreign": [], "inspect_doc": [], "analyse_spectrum": []}
    for _ in range(runs):
        t0 = time.perf_counter()
        log = read_foreign(path)
        t1 = time.perf_counter()
        inspect_doc(log)
        t2 = time.perf_counter()
        analyse_spectrum(log)
        t3 = time.perf_counter()
        parts["read_foreign"].append(t1 - t0), parts["inspect_doc"].append(t2 - t1), parts["analyse_spectrum"].append(t3 - t2)
        del log
    print(f"  the parts in-process (median of {runs}; each command reads the file once):")
    for k, v in parts.items():
        print(f"    {k:<17} {statistics.median(v):6.2f} s  ({min(v):.2f} .. {max(v):.2f})")
    est = 2 * statistics.median(parts["read_foreign"]) + statistics.median(parts["inspect_doc"]) + statistics.median(parts["analyse_spectrum"])
    print(f"    2 x read + inspect_doc + analyse_spectrum = {est:.2f} s of the {med:.2f} s the two commands take")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gb", type=float, default=1.0, help="size of each foreign CSV (GB, 10^9 bytes; default 1)")
    parser.add_argument("--rounds", type=int, default=5, help="paired read rounds per file (default 5)")
    parser.add_argument("--runs", type=int, default=5, help="rounds of the whole commands and of the parts (default 5)")
    parser.add_argument("--minutes", type=float, default=60.0, help="length of the 1.6 kHz recording (default 60)")
    parser.add_argument("--skip", choices=("read", "hour"), help="leave out one of the two parts")
    parser.add_argument("--tmp", help="folder for the generated files (default: the system's temporary folder)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(dir=args.tmp, prefix="bench_foreign_scale_") as tmp:
        d = Path(tmp)
        free = shutil.disk_usage(d).free
        need = (2 * args.gb * 1e9 if args.skip != "read" else 0) + (0.3e9 * args.minutes / 60 if args.skip != "hour" else 0)
        if free < 1.2 * need:
            sys.exit(f"error: {d}: {free / 1e9:.1f} GB free, the files need {need / 1e9:.1f} GB")
        target = int(args.gb * 1e9)
        if args.skip != "read":
            t0 = time.perf_counter()
            narrow = d / "klipper_raw.csv"
            write_klipper(narrow, rows=int(target / 50.5), rate=3200.0, seed=1)
            wide = d / "cnc_trace.csv"
            _, wide_rows = write_cnc(wide, target, seed=2)
            print(f"generated {narrow.name} ({narrow.stat().st_size / 1e6:.0f} MB) and {wide.name} ({wide.stat().st_size / 1e6:.0f} MB, {wide_rows:,} rows x 48 columns) in {time.perf_counter() - t0:.0f} s")
            bench_read("narrow (Klipper raw, 4 numeric columns, %.6f)", narrow, args.rounds)
            narrow.unlink()
            bench_read("wide (CNC trace, 47 numeric columns %.2E + a text column)", wide, args.rounds)
            wide.unlink()
        if args.skip != "hour":
            rows = int(round(args.minutes * 60 * 1600))
            hour = d / "klipper_1600hz_hour.csv"
            t0 = time.perf_counter()
            write_klipper(hour, rows=rows, rate=1600.0, seed=3)
            print(f"\ngenerated {hour.name} in {time.perf_counter() - t0:.0f} s")
            bench_hour(hour, rows, args.runs)
    print(f"\nmemory peak of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:,.0f} MB")


if __name__ == "__main__":
    main()
