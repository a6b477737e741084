"""Declarative pipelines: TOML files of named steps (``pipelines/README.md``), validated into a
:class:`~workbench.pipeline.plan.Plan` and run with a step cache into a report folder."""

from workbench.pipeline.plan import Plan, load_pipeline
from workbench.pipeline.runner import RunResult, run_pipeline

__all__ = ["Plan", "RunResult", "load_pipeline", "run_pipeline"]
