"""The package's layers point one way (issue 22): every import in ``workbench/`` (module level or
inside a function) goes to its own layer or a lower one. From the bottom: a base every stage may
use (errors, files, provenance, the seed's figures), the pipeline machinery (it imports no stage
and no report module: the driver on top imports the steps and the report's hooks and hands them to it), the stages along the data flow,
the visualization, the reports, and on top what uses them all (the example-data catalogue, the CLI)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = [
    {"workbench", "workbench.errors", "workbench.files", "workbench.lti", "workbench.provenance", "workbench.seed", "workbench.settings"},
    {"workbench.pipeline"},
    {"workbench.path"},
    {"workbench.machine"},
    {"workbench.ingest"},
    {"workbench.identify"},
    {"workbench.twin"},
    {"workbench.feedrate"},
    {"workbench.viz"},
    {"workbench.report"},
    {"workbench.catalog", "workbench.driver", "workbench.cli", "workbench.__main__"},
]


def unit(module: str) -> str:
    """``workbench.feedrate.lp`` -> ``workbench.feedrate``; ``workbench.errors`` -> itself."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else parts[0]


def layer(module: str) -> int:
    u = unit(module)
    for i, names in enumerate(LAYERS):
        if u in names:
            return i
    raise AssertionError(f"{module}: in no layer of tests/test_layers.py (add it where it belongs)")


def imports(path: Path):
    """``(line, imported module)`` of every workbench import in a file, module level or nested."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "workbench":
                    yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.split(".")[0] == "workbench":
            if node.module == "workbench":  # `from workbench import x`: the package's face, or its modules
                for a in node.names:
                    yield node.lineno, f"workbench.{a.name}" if (ROOT / "workbench" / f"{a.name}.py").exists() or (ROOT / "workbench" / a.name).is_dir() else "workbench"
            else:
                yield node.lineno, node.module


def modules():
    for path in sorted((ROOT / "workbench").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        yield path, ".".join(p for p in rel.parts if p != "__init__")


def test_every_module_is_in_a_layer():
    for _, module in modules():
        layer(module)


def test_no_import_runs_up_the_layers():
    up = []
    for path, module in modules():
        for line, target in imports(path):
            if layer(target) > layer(module):
                up.append(f"{path.relative_to(ROOT)}:{line} imports {target} (layer {layer(target)} above {layer(module)})")
    assert not up, "imports that run up the layers:\n" + "\n".join(up)


def test_the_layer_check_sees_nested_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef g():\n    from workbench.report.render import write_report\n    import workbench.cli\n")
    assert list(imports(f)) == [(4, "workbench.report.render"), (5, "workbench.cli")]
