"""Pipeline step ``frf_test_log``: a swept-sine test on the simulated machine, as a run log (see
``pipelines/README.md``). It lives above the machine it simulates (ingest may import machine; the
machine imports no stage above it), in its own module so that the steps that read logs
(:mod:`workbench.ingest.steps`) do not carry the simulator in their code version."""

from __future__ import annotations

from workbench.machine.spec import MAX_TEST_S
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
    },
)
def frf_test_log(machine, *, axis, parts_off, duration_s, seed, progress=None):
    """The swept-sine FRF test of one axis ([frf_test] of the machine file) simulated, as a run log."""
    from workbench.errors import SimulationInputError
    from workbench.ingest import from_simulated
    from workbench.machine import frf_test_run, load_machine
    from workbench.machine.simulator import Parts

    spec = load_machine(machine)
    if axis not in spec.axes:
        raise SimulationInputError(f"{machine}: no axis {axis!r} (axes: {', '.join(spec.axes)})")
    parts = Parts.nominal_only() if "all" in parts_off else Parts().without(*parts_off)
    if progress:
        progress(f"simulating the {axis} test, parts on: {', '.join(parts.enabled()) or 'none'}")
    _, sim = frf_test_run(spec, axis, parts=parts, seed=seed, duration_s=duration_s)
    return from_simulated(sim, test=f"frf_{axis}", description=f"simulated swept-sine test of {axis}, parts on: {', '.join(parts.enabled()) or 'none'}")
