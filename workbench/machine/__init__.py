"""The simulated reference machine: machine files, axis dynamics, disturbances, sensors, test signals.

Public API::

    spec = load_machine()                       # datasets/machines/reference_machine.toml
    machine = SimulatedMachine(spec, parts=Parts(), scenario="air", seed=0)
    batch = machine.step({"x": x_c, "y": y_c})  # carried state: call again with the next batch
    test, run = frf_test_run(spec, "x")         # the swept-sine FRF test of one axis
"""

from workbench.machine.dynamics import ModalAxis, build_axis, inverse_zoh
from workbench.machine.signals import FrfTestCommand, SimulatedRun, frf_test_command, frf_test_run, simulate_run
from workbench.machine.simulator import MachineBatch, Parts, SimulatedMachine
from workbench.machine.spec import REFERENCE_MACHINE, MachineSpec, load_machine, parse_machine

__all__ = [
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
