"""One home for every setting (issue 22): each stage's settings dataclass declares a setting's
default, unit, range and help once; library functions take their defaults from it, pipeline step
parameters and CLI flags are generated from it, and nothing else declares them again."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import workbench.feedrate.settings as feedrate_settings
import workbench.identify.settings as identify_settings
import workbench.twin.sec31 as sec31
import workbench.twin.settings as twin_settings
from workbench.settings import REGISTRY, SettingError, check, specs

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "workbench"
CLASSES = {
    twin_settings.TwinSettings: twin_settings,
    sec31.Sec31Settings: sec31,
    feedrate_settings.LimitSettings: feedrate_settings,
    feedrate_settings.LoopSettings: feedrate_settings,
    identify_settings.IdentifySettings: identify_settings,
    identify_settings.OrderScanSettings: identify_settings,
    twin_settings.LpfbsSettings: twin_settings,
    feedrate_settings.BoundSettings: feedrate_settings,
}
#: a name shared by a setting and a different quantity in its scope: (file, name) -> what it is
DISTINCT = {
    ("workbench/cli/simulate.py", "a_max_m_s2"): "`simulate butterfly`: the acceleration of a simulated example run (BUTTERFLY_EXAMPLE_FEED in m/s²), not the planner's limit",
    # logs other tools wrote (issue 36): their own methods' settings, not the swept-sine identification's
    ("workbench/identify/impact.py", "overlap"): "io_frf: the Welch overlap of any input/output pair (a servo trace's), not the FRF test's",
    ("workbench/identify/impact.py", "window"): "io_frf: the Welch window of any input/output pair, not the FRF test's",
    ("workbench/identify/modal.py", "method"): "fit_modes: the modal fit's pole estimator (lscf | peak), not the transfer-function fit's method",
    ("workbench/identify/real_steps.py", "band_hz"): "log_analysis: the band of a foreign log's spectrum and modal fit (none: chosen from its noise), not the FRF test's",
    ("workbench/identify/spectrum.py", "segment_s"): "spectrogram: its segment (0.5 s: the time resolution of a sweep), not the FRF test's Welch segment",
    ("workbench/identify/spectrum.py", "overlap"): "spectrogram: its segments' overlap, not the FRF test's Welch overlap",
}
LITERALS = (ast.Constant, ast.Tuple, ast.List, ast.UnaryOp, ast.BinOp, ast.Call)


def _literal(node) -> bool:
    """A default written out (a number, string, tuple, float("inf")...), not None and not a reference to a setting."""
    return isinstance(node, LITERALS) and not (isinstance(node, ast.Constant) and node.value is None)


def _scope(module) -> list[Path]:
    """The files that must not declare the settings of ``module`` again: its stage package, every
    file that imports it, and the CLI's modules."""
    name = module.__name__
    stage = PKG / name.split(".")[1] if name.count(".") >= 2 else None
    files = set(stage.rglob("*.py")) if stage is not None and stage.is_dir() else {Path(module.__file__)}
    for path in PKG.rglob("*.py"):
        if name in path.read_text():
            files.add(path)
    files.update((PKG / "cli").glob("*.py"))
    return sorted(files)


def _class_lines(path: Path, name: str) -> range:
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ClassDef) and node.name == name:
            return range(node.lineno, node.end_lineno + 1)
    raise AssertionError(f"{path}: no class {name}")


def _declarations(path: Path, names: set[str], defaults: dict | None = None):
    """``(line, name, what)`` of every default of one of ``names`` declared in ``path``: a function
    parameter's literal default, a step ``Param`` written by hand, an argparse flag's literal default,
    and (given the settings' ``defaults`` by name) a call's keyword written out with the default's value."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults)) + [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            for arg, d in pairs:
                if arg.arg in names and _literal(d):
                    yield node.lineno, arg.arg, f"def {node.name}(... {arg.arg}={ast.unparse(d)})"
        elif isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if isinstance(k, ast.Constant) and k.value in names and isinstance(v, ast.Call) and getattr(v.func, "id", "") == "Param":
                    yield v.lineno, k.value, f'"{k.value}": Param(...) written by hand'
        if isinstance(node, ast.Call) and defaults is not None:  # a call that writes a setting's default out
            for k in node.keywords:
                if k.arg in names and isinstance(k.value, ast.Constant) and k.value.value is not None and not isinstance(k.value.value, bool) and k.value.value == defaults[k.arg]:
                    yield k.value.lineno, k.arg, f"a call's {k.arg}={ast.unparse(k.value)}, the setting's default written out"
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument" and node.args and isinstance(node.args[0], ast.Constant):
            flag = str(node.args[0].value)
            name = flag.lstrip("-").replace("-", "_")
            dflt = [k.value for k in node.keywords if k.arg == "default"]
            if flag.startswith("--") and name in names and dflt and _literal(dflt[0]):
                yield node.lineno, name, f"add_argument({flag!r}, default={ast.unparse(dflt[0])})"


def test_every_stage_declares_its_settings_once():
    assert set(CLASSES) <= set(REGISTRY)
    found, used = [], set()
    for cls, module in CLASSES.items():
        names = set(specs(cls))
        defaults = {n: s.default for n, s in specs(cls).items()}
        for path in _scope(module):
            rel = path.relative_to(ROOT).as_posix()
            own = _class_lines(path, cls.__name__) if path == Path(module.__file__) else range(0)
            for line, name, what in _declarations(path, names, defaults):
                if (rel, name) in DISTINCT:
                    used.add((rel, name))
                elif line not in own:  # the declaration itself aside
                    found.append(f"{rel}:{line}: {cls.__name__}.{name} declared again: {what}")
    assert not found, "settings declared outside their settings class:\n" + "\n".join(found)
    assert used == set(DISTINCT), f"stale exceptions: {set(DISTINCT) - used}"


def test_the_check_finds_a_setting_declared_twice(tmp_path):
    """The test above can fail: the forms it looks for, written into a file, are found."""
    f = tmp_path / "m.py"
    f.write_text('def f(*, n2: int = 2, n3=TWIN.n3, other=None): pass\n'
                 'P = {"forgetting": Param("float", "f0", default=1.0)}\n'
                 'parser.add_argument("--ridge-lambda", type=float, default=0.01)\n'
                 'fit(x, n3=30, n_w=7)\n')  # fmt: skip  (n3=30 writes the default out; n_w=7 is a choice)
    tw = specs(twin_settings.TwinSettings)
    hits = sorted(name for _, name, _ in _declarations(f, set(tw), {n: s.default for n, s in tw.items()}))
    assert hits == ["forgetting", "n2", "n3", "ridge_lambda"]


def test_steps_take_their_parameters_from_the_settings():
    """Defaults, ranges and choices of step parameters are the settings' own (generated)."""
    from workbench.pipeline.registry import registry

    reg = registry()
    twin = specs(twin_settings.TWIN)
    for step in ("twin_evaluation", "feedrate_comparison"):
        for name in ("n2", "n3", "ridge_lambda", "forgetting", "feature_unit", "n_w"):
            p, s = reg[step].params[name], twin[name]
            assert (p.default, p.min, p.max, tuple(p.choices)) == (s.default, s.min, s.max, s.choices), (step, name)
    assert reg["sec31_run"].params["n3"].default == sec31.SEC31_TWIN.n3 == 20 and reg["sec31_run"].params["n_w"].default == 20
    ident = specs(identify_settings.IDENTIFY)
    for name, s in ident.items():
        p = reg["axis_model"].params[name]
        assert (p.min, p.max, tuple(p.choices), p.optional) == (s.min, s.max, s.choices, s.optional), name
        assert p.default == (list(s.default) if isinstance(s.default, tuple) else s.default), name
    for name in ("v_max_mm_s", "a_max_m_s2"):
        assert reg["time_optimal_bound"].params[name].default == reg["feedrate_comparison"].params[name].default == getattr(feedrate_settings.LIMITS, name)


def test_a_setting_out_of_range_is_refused_alike_by_the_library_the_step_and_the_cli(tmp_path):
    from workbench.errors import TwinError
    from workbench.pipeline.schema import SchemaViolation
    from workbench.pipeline.registry import registry
    from workbench.twin.hybrid import HybridModel

    x = np.sin(np.arange(200) * 0.05)
    with pytest.raises(TwinError, match=r"forgetting: expected a number >= 0\.5, found 0\.3"):
        HybridModel(forgetting=0.3).fit(x, x)
    with pytest.raises(SchemaViolation, match=r">= 0\.5"):
        registry()["twin_evaluation"].params["forgetting"].check(0.3)
    with pytest.raises(SettingError, match="margin: expected one of adaptive, fixed"):
        check(feedrate_settings.LoopSettings, "margin", "wide")
    r = subprocess.run([sys.executable, "-m", "workbench", "identify", str(ROOT / "datasets" / "frf_x.mcap"), "--overlap", "0.99", "--out", str(tmp_path / "m.json")],
                       capture_output=True, text=True, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2 and "--overlap: expected a number <= 0.95, found 0.99" in r.stderr and not (tmp_path / "m.json").exists()


def test_a_settings_class_refuses_a_default_outside_its_own_range():
    from workbench.settings import setting, settings

    with pytest.raises(SettingError, match="k: expected a number <= 1"):

        @settings
        class Bad:
            k: float = setting(2.0, "a fraction", max=1.0)
