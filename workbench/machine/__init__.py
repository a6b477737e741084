"""The simulated reference machine: machine files, axis dynamics, disturbances, sensors, test signals.

Public API::

    spec = load_machine()                       # datasets/machines/reference_machine.toml
    machine = SimulatedMachine(spec, parts=Parts(), scenario="air", seed=0)
    batch = machine.step({"x": x_c, "y": y_c})  # carried state: call again with the next batch
    test, run = frf_test_run(spec, "x")         # the swept-sine FRF test of one axis
"""

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported on first use (see __getattr__): loading a pipeline need not import scipy.signal
    from workbench.machine.dynamics import ModalAxis, build_axis, inverse_zoh, true_linear_model
    from workbench.machine.signals import FrfTestCommand, SimulatedRun, frf_test_command, frf_test_run, simulate_run
    from workbench.machine.simulator import MachineBatch, Parts, SimulatedMachine, run_conditions
    from workbench.machine.spec import REFERENCE_MACHINE, MachineSpec, load_machine, parse_machine

_WHERE = {
    "dynamics": ("ModalAxis", "build_axis", "inverse_zoh", "true_linear_model"),
    "signals": ("FrfTestCommand", "SimulatedRun", "frf_test_command", "frf_test_run", "simulate_run"),
    "simulator": ("MachineBatch", "Parts", "SimulatedMachine", "run_conditions"),
    "spec": ("REFERENCE_MACHINE", "MachineSpec", "load_machine", "parse_machine"),
}
_MODULE_OF = {name: mod for mod, names in _WHERE.items() for name in names}


def __getattr__(name: str):
    if name in _MODULE_OF:
        import importlib

        value = getattr(importlib.import_module(f"workbench.machine.{_MODULE_OF[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'workbench.machine' has no attribute {name!r}")


__all__ = [
    "true_linear_model",
    "REFERENCE_MACHINE",
    "FrfTestCommand",
    "MachineBatch",
    "MachineSpec",
    "ModalAxis",
    "Parts",
    "SimulatedMachine",
    "SimulatedRun",
    "build_axis",
    "frf_test_command",
    "frf_test_run",
    "inverse_zoh",
    "load_machine",
    "parse_machine",
    "simulate_run",
]
