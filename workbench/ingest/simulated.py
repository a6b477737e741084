"""Pipeline step ``frf_test_log``: a swept-sine test on the simulated machine, as a run log (see
``pipelines/README.md``). It lives above the machine it simulates (ingest may import machine; the
machine imports no stage above it), in its own module so that the steps that read logs
(:mod:`workbench.ingest.steps`) do not carry the simulator in their code version."""

from __future__ import annotations

from workbench.machine.spec import FEED_CHIRP_DEFAULTS as _D
from workbench.machine.spec import FRF_DESIGNS, MAX_TEST_S
from workbench.pipeline.registry import step
from workbench.pipeline.schema import Input, Param

#: ``Parts.names()`` of the simulator, written out so that loading a pipeline does not import it
#: (scipy.signal: 1 s); a test keeps the two equal.
PART_NAMES = ("mode", "lag", "friction", "cutting", "accel_noise", "accel_bias", "clock_error", "quantization")


@step(
    produces="run_log",
    inputs={
        "machine": Input("file", "a machine file (schema of the reference machine)", default="datasets/machines/reference_machine.toml"),
    },
    params={
        "axis": Param("str", "the axis the swept sine moves (the others are held at 0 mm)"),
        "parts_off": Param(
            "str[]",
            "non-nominal parts switched off; [\"all\"] leaves the nominal dynamics (Eq. 16) with ideal sensors",
            default=[],
            choices=(*PART_NAMES, "all"),
        ),
        "duration_s": Param("float", "test length (default: the machine file's frf_test.duration_s)", unit="s", optional=True, min=1.0, max=MAX_TEST_S),
        "seed": Param("int", "seed of the sensor noise", default=0, min=0),
        "design": Param("str", "test design (default: the machine file's frf_test.design, \"chirp\" if it has none)", optional=True, choices=FRF_DESIGNS),
        "feed_mm_s": Param("float", f"feed-chirp: the feed the chirp rides on (default: the file's, else {_D['feed_mm_s']:g})", unit="mm/s", optional=True, min=1e-3),
        "stroke_mm": Param("float", f"feed-chirp: travel of one stroke (default: the file's, else {_D['stroke_mm']:g})", unit="mm", optional=True, min=1e-3),
        "chirp_velocity_mm_s": Param("float", f"feed-chirp: the chirp's commanded velocity amplitude (default: the file's, else {_D['chirp_velocity_mm_s']:g})", unit="mm/s", optional=True, min=1e-6),
        "settle_s": Param("float", f"feed-chirp: constant feed before and after each piece of the sweep (default: the file's, else {_D['settle_s']:g})", unit="s", optional=True, min=0.0),
    },
)
def frf_test_log(machine, *, axis, parts_off, duration_s, seed, design=None, feed_mm_s=None, stroke_mm=None, chirp_velocity_mm_s=None, settle_s=None, progress=None):
    """The identification test of one axis ([frf_test] of the machine file, its keys overridden by
    the step's) simulated, as a run log with the truth in its metadata."""
    from workbench.errors import SimulationInputError
    from workbench.machine import load_machine
    from workbench.machine.simulator import Parts

    spec = load_machine(machine)
    if axis not in spec.axes:
        raise SimulationInputError(f"{machine}: no axis {axis!r} (axes: {', '.join(spec.axes)})")
    parts = Parts.nominal_only() if "all" in parts_off else Parts().without(*parts_off)
    test = frf_test_spec(spec, design=design, feed_mm_s=feed_mm_s, stroke_mm=stroke_mm, chirp_velocity_mm_s=chirp_velocity_mm_s, settle_s=settle_s)
    if progress:
        progress(f"simulating the {axis} test ({test.design}), parts on: {', '.join(parts.enabled()) or 'none'}")
    return simulated_frf_log(spec, axis, parts=parts, seed=seed, duration_s=duration_s, test=test)


def frf_test_spec(spec, **overrides):
    """The machine file's ``[frf_test]`` with the given keys replaced (None: keep the file's)."""
    from dataclasses import replace

    return replace(spec.frf_test, **{k: v for k, v in overrides.items() if v is not None})


def simulated_frf_log(spec, axis: str, *, parts=None, seed: int = 0, duration_s: float | None = None, test=None, description: str = "", name: str = ""):
    """The identification test of ``axis`` simulated on ``spec`` as a run log (see :func:`simulated_frf_test`)."""
    return simulated_frf_test(spec, axis, parts=parts, seed=seed, duration_s=duration_s, test=test, description=description, name=name)[1]


def simulated_frf_test(spec, axis: str, *, parts=None, seed: int = 0, duration_s: float | None = None, test=None, description: str = "", name: str = ""):
    """The identification test of ``axis`` simulated on ``spec``: ``(command, log)``, the
    :class:`~workbench.machine.signals.FrfTestCommand` and the :class:`~workbench.ingest.schema.RunLog`.

    Beside what :func:`~workbench.ingest.io.from_simulated` records, its metadata holds the test
    design (``frf_design``, ``frf_windows``) and the truth the identification is checked against
    (``truth_*``: the axis's true linear dynamics with the parts that are on, ZOH-sampled, as JSON
    coefficient lists; its structural mode; its static gain). ``name``: the log's test name (default ``frf_<axis>``).
    """
    import json

    import numpy as np

    from workbench.ingest import from_simulated
    from workbench.machine import frf_test_run
    from workbench.machine.dynamics import true_linear_model
    from workbench.machine.simulator import Parts

    parts = parts or Parts()
    command, sim = frf_test_run(spec, axis, parts=parts, seed=seed, duration_s=duration_s, test=test)
    ax = spec.axes[axis]
    true = true_linear_model(ax, spec.ts, mode=parts.mode, lag=parts.lag)
    num, den = true.num, true.den
    truth = {
        "truth_axis": axis,
        "truth_num": json.dumps([float(v) for v in num]),
        "truth_den": json.dumps([float(v) for v in den]),
        "truth_static_gain": repr(float(np.sum(num) / np.sum(den))),
    }
    if parts.mode:
        truth |= {"truth_mode_hz": repr(ax.mode_pole_hz), "truth_mode_damping": repr(ax.mode_pole_damping)}
    design = "swept-sine test" if command.design == "chirp" else "feed-chirp test (a chirp riding on a constant feed, back and forth)"
    return command, from_simulated(
        sim,
        test=name or f"frf_{axis}",
        description=description or f"simulated {design} of {axis}, parts on: {', '.join(parts.enabled()) or 'none'}",
        extra={**command.log_extra, **truth},
    )
