"""Speed of the simulated reference machine: simulated seconds per wall-clock second.

Both axes move at once (the swept-sine test on x, the same chirp scaled on y), every part on
(mode, lag, friction, encoders quantized, accelerometers at 2 kHz with noise, bias and clock
error); air cutting and machining. Cases:

- one shot: the whole 60 s command in one ``step`` (replaying or generating a log);
- closed loop: batches of 30 samples (the paper's window n_w = 30), as the feedrate loop feeds it;
- one hour: 3600 s in batches of 60 s (hour-long logs);
- baseline: ``scipy.signal.lfilter`` of Eq. 16 on the same commands (encoder-only nominal model),
  the cheapest possible simulation, in the same process.

Run:  python benchmarks/bench_machine.py [--repeat 3] [--no-hour]
Goal (issue 2): at least 200x real time with sensors on.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.signal

from workbench.machine import Parts, SimulatedMachine, frf_test_command, load_machine


def best_of(repeat, fn):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-hour", action="store_true", help="skip the one-hour run")
    args = parser.parse_args()

    spec = load_machine()
    x_c = frf_test_command(spec, "x").x_c
    cmd = {"x": x_c, "y": 0.5 * x_c}
    duration = x_c.size * spec.ts

    t0 = time.perf_counter()
    SimulatedMachine(spec, parts=Parts(), scenario="air")
    build_s = time.perf_counter() - t0

    rows = []

    def one_shot(scenario):
        m = SimulatedMachine(spec, parts=Parts(), scenario=scenario)
        return lambda: (m.reset(), m.step(cmd))

    def batches(scenario, n):
        m = SimulatedMachine(spec, parts=Parts(), scenario=scenario)

        def run():
            m.reset()
            for s in range(0, x_c.size, n):
                m.step({a: v[s : s + n] for a, v in cmd.items()})

        return run

    def baseline():
        for a, u in cmd.items():
            ax = spec.axes[a]
            scipy.signal.lfilter(np.r_[0.0, ax.nominal_num], ax.nominal_den, u)

    base_s = best_of(args.repeat, baseline)
    for scenario in ("air", "machining"):
        rows.append((f"one shot, {scenario}", duration, best_of(args.repeat, one_shot(scenario))))
        rows.append((f"closed loop n=30, {scenario}", duration, best_of(args.repeat, batches(scenario, 30))))
    if not args.no_hour:
        m = SimulatedMachine(spec, parts=Parts(), scenario="machining")
        t0 = time.perf_counter()
        for _ in range(60):
            m.step(cmd)
        rows.append(("one hour in 60 s batches, machining", 3600.0, time.perf_counter() - t0))

    print(f"simulated reference machine ({spec.name}), both axes, all parts on, accelerometer {spec.accelerometer.sample_rate_hz:g} Hz")
    print(f"model build (inverse ZOH, series, modal form): {build_s * 1e3:.0f} ms, once per machine")
    print(f"{'case':40s} {'simulated s':>12s} {'wall s':>9s} {'x real time':>12s} {'vs lfilter':>11s}")
    print(f"{'baseline: lfilter of Eq. 16 (encoders only)':40s} {duration:12.0f} {base_s:9.4f} {duration / base_s:12.0f} {1.0:11.1f}")
    for name, sim_s, wall in rows:
        per_s_base = base_s / duration
        print(f"{name:40s} {sim_s:12.0f} {wall:9.3f} {sim_s / wall:12.0f} {wall / sim_s / per_s_base:10.0f}x")


if __name__ == "__main__":
    main()
