"""Progress of a pipeline run: a live rich display on a terminal, plain lines elsewhere.

Both show, for each step, its place in the run, its name and function, what it is doing (the
messages a step sends through its ``progress`` argument), and its elapsed time, then whether it
was computed or came from the cache.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def _label(index: int, total: int, step) -> str:
    return f"[{index + 1}/{total}] {step.name} ({step.spec.name})"


class LineReporter:
    """One line per finished step (and per status message) on ``stream``: for logs and CI."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream or sys.stderr
        self._steps: dict[str, tuple[str, float]] = {}  # step name -> (label, start time); several at once in a parallel run
        self._last = ""

    def start(self, index, total, step):
        self._steps[step.name] = (_label(index, total, step), time.perf_counter())
        self._last = step.name

    def status(self, message, name=None):
        label, t0 = self._steps.get(name or self._last, ("", time.perf_counter()))
        print(f"{label}: {message} ({time.perf_counter() - t0:.1f} s)", file=self.stream, flush=True)

    def done(self, outcome):
        what = "from the cache" if outcome.cached else f"computed in {outcome.wall_s:.2f} s"
        label, _ = self._steps.pop(outcome.name, (outcome.name, 0.0))
        print(f"{label}: {what}", file=self.stream, flush=True)

    def close(self):
        pass


class RichReporter:
    """A live display (rich): a spinner and the elapsed time of the running step, a line per step."""

    def __init__(self, stream: TextIO | None = None):
        from rich.console import Console
        from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.console = Console(file=stream or sys.stderr)
        self.progress = Progress(
            SpinnerColumn(finished_text="[green]✓[/]"),
            TextColumn("{task.description}"),
            TextColumn("[dim]{task.fields[status]}"),
            TimeElapsedColumn(),
            console=self.console,
            transient=False,
        )
        self.progress.start()
        self._tasks: dict[str, tuple] = {}  # step name -> (task, label); several at once in a parallel run
        self._last = ""

    def start(self, index, total, step):
        label = _label(index, total, step)
        self._tasks[step.name] = (self.progress.add_task(label, total=1, status=""), label)
        self._last = step.name

    def status(self, message, name=None):
        task = self._tasks.get(name or self._last)
        if task is not None:
            self.progress.update(task[0], status=message)

    def done(self, outcome):
        task, label = self._tasks.pop(outcome.name)
        what = "[green]from the cache[/]" if outcome.cached else f"[yellow]computed[/] in {outcome.wall_s:.2f} s"
        self.progress.update(task, completed=1, status="", description=f"{label}: {what}")
        self.progress.stop_task(task)

    def close(self):
        self.progress.stop()


def reporter_for(stream: TextIO | None = None):
    """A :class:`RichReporter` on a terminal, else a :class:`LineReporter`."""
    s = stream or sys.stderr
    return RichReporter(s) if s.isatty() else LineReporter(s)
