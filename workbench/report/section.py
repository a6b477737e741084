"""What report steps produce: a :class:`Section` of text, tables and figures, with its metrics.

Sections are plain data (picklable, so the step cache keeps them): figures are SVG text made by
:func:`svg_figure`, tables are rows of already formatted strings. The runner assembles the
sections of a pipeline into ``index.html``, ``report.md`` and ``metrics.json``
(:mod:`workbench.report.render`).
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Text:
    """Paragraphs in a small Markdown subset: blank-line paragraphs, ``- `` bullets, `code`, **bold**,
    and ``[text](file)`` links to files of the report folder (relative paths only)."""

    markdown: str


@dataclass(frozen=True)
class Table:
    """A table: ``columns`` names (with units), ``rows`` of formatted cells, a caption above it."""

    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    caption: str = ""

    def __post_init__(self):
        for r in self.rows:
            if len(r) != len(self.columns):
                raise ValueError(f"table {self.caption!r}: a row has {len(r)} cells for {len(self.columns)} columns")


@dataclass(frozen=True)
class Figure:
    """An SVG figure (inline in the HTML report, a file ``figures/<name>.svg`` beside report.md)."""

    name: str
    svg: str
    caption: str = ""


Block = Text | Table | Figure


@dataclass(frozen=True)
class Section:
    """A part of a report: ``metrics`` go to metrics.json under the step's name; ``files`` (name ->
    bytes) are written into the report folder (e.g. the model files)."""

    title: str
    blocks: tuple[Block, ...]
    metrics: dict = field(default_factory=dict)
    files: dict[str, bytes] = field(default_factory=dict)


_PROLOG = re.compile(r"^.*?(?=<svg)", re.S)


def svg_figure(fig, *, name: str, caption: str = "", close: bool = True) -> Figure:
    """A matplotlib figure as a :class:`Figure` (deterministic SVG: fixed id salt, no date)."""
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": name}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    if close:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return Figure(name=name, svg=_PROLOG.sub("", buf.getvalue(), count=1), caption=caption)


def fmt(value: float | None, digits: int = 4) -> str:
    """A number for a table cell: ``digits`` significant figures, '-' for None/NaN."""
    import math

    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}g}"
