"""Seeded mutations of an example log in every format the workbench writes (issue 21): how many
reads return changed data without an error (silent corruptions: the target is 0; "same data":
read without an error and identical, "no-op" of those: the mutation changed no byte), end in an
exception that is not a LogError (tracebacks: 0), or modify their input (0).

Each case converts ``datasets/butterfly_air.mcap`` (26 s of both axes and the accelerometers) to
the format, then damages one of the files written with one mutation drawn from a seeded generator:
a truncation, one to four flipped bytes, a changed digit or a changed metadata character (text
formats), and reads it back with ``read_run``. The unit tests run the same property on a small
fixture under hypothesis (``tests/test_ingest_fuzz.py``); this runs it on a real-sized log.

Run:  python benchmarks/fuzz_example_logs.py [--cases 300] [--formats csv,parquet,mcap-block,mcap-sample] [--seed 0]
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def mutate(data: bytes, rng: np.random.Generator, text: bool) -> tuple[bytes, str]:
    kinds = ["truncate", "flip"] + (["digit", "metadata"] if text else [])
    kind = kinds[rng.integers(len(kinds))]
    b = bytearray(data)
    if kind == "truncate":
        return bytes(b[: int(rng.integers(0, len(b)))]), kind
    if kind == "flip":
        for _ in range(int(rng.integers(1, 5))):
            b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
        return bytes(b), kind
    if kind == "digit":
        digits = np.flatnonzero((np.frombuffer(data, np.uint8) >= 48) & (np.frombuffer(data, np.uint8) <= 57))
        i = int(digits[rng.integers(digits.size)])
        b[i] = 48 + (b[i] - 48 + int(rng.integers(1, 10))) % 10
        return bytes(b), kind
    head = data.find(b"\nt_")  # the metadata lines end where the column names start
    if head <= 0:
        return mutate(data, rng, False)
    i = int(rng.integers(0, head))
    b[i] = (b[i] + int(rng.integers(1, 95))) % 95 + 32 if b[i] != 10 else b[i]
    return bytes(b), kind


def same(run, ref) -> bool:
    if run.meta != ref.meta or run.t_s.size != ref.t_s.size or not np.array_equal(run.t_s, ref.t_s):
        return False
    if any(not np.array_equal(v, ref.controller_columns()[k]) for k, v in run.controller_columns().items()):
        return False
    if run.has_accel != ref.has_accel or (run.has_accel and not np.array_equal(run.accel_t_dev_s, ref.accel_t_dev_s)):
        return False
    return all(np.array_equal(v, ref.accel_columns()[k]) for k, v in run.accel_columns().items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=300, help="mutations per format")
    ap.add_argument("--formats", default="csv,parquet,mcap-block,mcap-sample")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from workbench.errors import LogError
    from workbench.ingest import read_run, write_run

    src = REPO / "datasets" / "butterfly_air.mcap"
    original = read_run(src)
    print(f"{src.relative_to(REPO)}: {original.t_s.size} controller samples, {original.accel_t_dev_s.size} accelerometer samples; {args.cases} mutations per format, seed {args.seed}")
    print(f"{'format':<12}{'errors':>8}{'same data':>11}{'(no-op)':>9}{'silent':>8}{'tracebacks':>12}{'inputs modified':>17}   mutations   s")
    for fmt in args.formats.split(","):
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            suffix, enc = (fmt.split("-") + ["block"])[:2] if fmt.startswith("mcap") else (fmt, "block")
            files = write_run(original, tmp / f"run.{suffix}", encoding=enc) if suffix == "mcap" else write_run(original, tmp / f"run.{suffix}")
            pristine = {f.name: f.read_bytes() for f in files}
            ref = read_run(files[0])
            assert same(ref, original) or suffix != "mcap"
            rng = np.random.default_rng(args.seed)
            out, kinds, bad = Counter(), Counter(), []
            for case in range(args.cases):
                target = files[int(rng.integers(len(files)))]
                data, kind = mutate(pristine[target.name], rng, text=suffix == "csv")
                kinds[kind] += 1
                for f in files:
                    f.write_bytes(data if f == target else pristine[f.name])
                digest = hashlib.sha256(data).hexdigest()
                try:
                    run = read_run(files[0])
                    out["same data" if same(run, ref) else "silent"] += 1
                    if same(run, ref) and data == pristine[target.name]:
                        out["no-op"] += 1  # the mutation left the bytes as they were (a metadata character on a newline)
                    if not same(run, ref):
                        bad.append((case, kind, target.name))
                except LogError:
                    out["errors"] += 1
                except Exception as exc:  # noqa: BLE001 -- counted: the target is none
                    out["tracebacks"] += 1
                    bad.append((case, kind, f"{type(exc).__name__}: {exc}"[:80]))
                if hashlib.sha256(target.read_bytes()).hexdigest() != digest:
                    out["inputs modified"] += 1
        print(f"{fmt:<12}{out['errors']:>8}{out['same data']:>11}{out['no-op']:>9}{out['silent']:>8}{out['tracebacks']:>12}{out['inputs modified']:>17}   "
              f"{', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))}   {time.perf_counter() - t0:.0f}")  # fmt: skip
        for b in bad[:5]:
            print(f"    case {b[0]} ({b[1]}): {b[2]}")


if __name__ == "__main__":
    main()
