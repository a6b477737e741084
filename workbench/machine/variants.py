"""Machines that changed after they were measured (issue 37): the reference machine file with one
part changed, for plans made with the Ĝ identified on the machine as it was.

Each variant is the reference file's text with the changed keys rewritten (its comments kept) and a
header that says what changed and why; ``datasets/machines/changed/`` holds them, and
``tests/test_machine_spec.py`` checks that they are what :func:`variant_text` writes.
"""

from __future__ import annotations

import re
from pathlib import Path

from workbench.machine.spec import REFERENCE_MACHINE

#: name -> (what changed, {(table, key): factor or value}); factors multiply, "=" values replace
CHANGES: dict[str, tuple[str, dict]] = {
    "payload_x": ("a heavier payload on x: its structural mode (pole and zero) 15 % lower", {("axis.x", "mode_pole_hz"): 0.85, ("axis.x", "mode_zero_hz"): 0.85}),
    "friction_x2": ("friction doubled on both axes (worn guides)", {("axis.x", "coulomb_mm"): 2.0, ("axis.y", "coulomb_mm"): 2.0}),
    "cutting_x1_5": ("the cutting harmonics 1.5 times as large, at a new spindle speed (9000 rpm instead of 7000)", {("cutting", "amplitude_mm_at_30mm_s"): 1.5, ("cutting", "spindle_rpm"): "=9000"}),
    "lag_x1_3": ("the drives' lag 30 % longer on both axes", {("axis.x", "lag_tau_s"): 1.3, ("axis.y", "lag_tau_s"): 1.3}),
}

OUT_DIR = Path(__file__).resolve().parents[2] / "datasets" / "machines" / "changed"


def _fmt(v: float) -> str:
    return repr(round(float(v), 10))


def variant_text(name: str, base: str | None = None) -> str:
    """The machine file of variant ``name``: the reference's text with its keys changed."""
    what, changes = CHANGES[name]
    text = REFERENCE_MACHINE.read_text() if base is None else base
    lines, table = text.splitlines(), ""
    for i, line in enumerate(lines):
        head = re.match(r"^\[([^\]]+)\]", line)
        if head:
            table = head.group(1)
            continue
        m = re.match(r"^(\w+)(\s*=\s*)([^#]*?)(\s*(#.*)?)$", line)
        if not m or (table, m.group(1)) not in changes:
            continue
        change, value = changes[(table, m.group(1))], m.group(3).strip()
        if isinstance(change, str):
            new = change[1:]
        elif value.startswith("["):
            new = "[" + ", ".join(_fmt(float(x) * change) for x in value.strip("[]").split(",")) + "]"
        else:
            new = _fmt(float(value) * change)
        lines[i] = f"{m.group(1)}{m.group(2)}{new}  # changed (was {value})"
    head = [
        f"# CHANGED MACHINE '{name}' (issue 37): {what}.",
        "# Written by workbench.machine.variants from datasets/machines/reference_machine.toml; do not edit:",
        "# run `python -m workbench.machine.variants` to write them again. The reference's own text follows.",
        "#",
    ]
    out = "\n".join(head + lines) + "\n"
    return out.replace('name = "reference-desktop-cnc-v2"', f'name = "reference-desktop-cnc-v2-{name.replace("_", "-")}"', 1)


def main() -> None:
    from workbench.files import atomic_outputs

    OUT_DIR.mkdir(parents=True, exist_ok=True)
    for name in CHANGES:
        with atomic_outputs(OUT_DIR / f"{name}.toml") as (tmp,):
            tmp.write_text(variant_text(name))
        print(f"wrote {OUT_DIR.relative_to(OUT_DIR.parents[2])}/{name}.toml")


if __name__ == "__main__":
    main()
