"""The pipeline's driver: the step modules and the report's hooks, handed to the machinery.

The pipeline machinery (:mod:`workbench.pipeline`) is the package's lowest working layer and
imports no stage and no report module. This module, at the top, imports every module that
defines steps, in data-flow order, and the two report functions the machinery calls, and hands
them over (:func:`workbench.pipeline.registry.install`), as Hamilton's driver is handed its
modules. Importing it installs them; the CLI does, and so must any program that loads or runs a
pipeline or calls a step by name (``tests/conftest.py``, the benchmarks that call steps) before it
does so.

A new step module is added to :data:`STEP_MODULES` here (see ``docs/develop.md``, "Where do I add").
"""

from __future__ import annotations

from workbench.feedrate import steps as feedrate_steps
from workbench.identify import real_steps as identify_real_steps
from workbench.identify import steps as identify_steps
from workbench.ingest import simulated as ingest_simulated
from workbench.ingest import steps as ingest_steps
from workbench.pipeline.registry import install as _install
from workbench.report import feedrate as report_feedrate
from workbench.report import identification as report_identification
from workbench.report import paper as report_paper
from workbench.report import real_logs as report_real_logs
from workbench.report import twin as report_twin
from workbench.report.render import write_report
from workbench.report.sweep import sweep_section
from workbench.twin import steps as twin_steps

#: the modules that define steps, in data-flow order (the order of the step reference)
STEP_MODULES = (
    ingest_simulated,
    ingest_steps,
    identify_steps,
    identify_real_steps,
    twin_steps,
    feedrate_steps,
    report_identification,
    report_twin,
    report_feedrate,
    report_paper,
    report_real_logs,
)

#: the report's functions the machinery calls: the report folder and a sweep's summary section
HOOKS = {"write_report": write_report, "sweep_section": sweep_section}


def install() -> None:
    """Hand the steps and hooks to the machinery (again: a sweep's worker process calls this)."""
    _install(STEP_MODULES, HOOKS, installer=install)


install()
