"""The registry of pipeline steps, and each step's code version.

A step is a plain function registered with :func:`step`; its name is the function's name, which
says what it produces (``axis_model``, ``order_scan``). Its first arguments are its inputs, the
keyword-only ones its parameters; a ``progress`` keyword, if present, receives a callable
``progress(str)`` from the runner. Steps do not write files or mutate their inputs: they return
a value (the runner caches it and the report is written from it).

The steps live beside the stage they belong to (``workbench/<stage>/steps.py``). This machinery
imports none of them: the top of the package, :mod:`workbench.driver`, imports the step modules and
the report's hooks as any module imports another and hands them to :func:`install` (as Hamilton's
driver is handed its modules), so that every arrow of the package is an import statement.

A step's **code version** (part of its cache key) is a hash of the source of its module and of
every workbench module it imports, transitively (found by reading the import statements, without
importing), together with the versions of the numerical packages: a change to any code a step can
run invalidates its cached results, and nothing else does. The pipeline machinery itself
(``workbench.pipeline``) is left out: it runs steps but does not compute their results.
"""

from __future__ import annotations

import ast
import hashlib
import inspect
from functools import lru_cache
from pathlib import Path

from workbench.pipeline.schema import TYPES, Input, Param, StepSpec

#: the report package's functions the machinery calls (handed over by :func:`install`)
HOOK_NAMES = ("write_report", "sweep_section")

_REGISTRY: dict[str, StepSpec] = {}
_INSTALLED: dict = {"modules": (), "hooks": {}, "installer": None}
_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # .../workbench


def step(*, produces: str, inputs: dict[str, Input] | None = None, params: dict[str, Param] | None = None):
    """Register a step function (a decorator). See the module doc for the function's shape."""
    if produces not in TYPES or produces == "file":
        raise TypeError(f"produces {produces!r}: expected one of {', '.join(t for t in TYPES if t != 'file')}")
    inputs = dict(inputs or {})
    params = dict(params or {})

    def register(func):
        name = func.__name__
        sig = inspect.signature(func)
        takes_progress = "progress" in sig.parameters
        positional = [p.name for p in sig.parameters.values() if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        keyword = [p.name for p in sig.parameters.values() if p.kind == p.KEYWORD_ONLY and p.name != "progress"]
        if positional != list(inputs) or sorted(keyword) != sorted(params):
            raise TypeError(
                f"step {name}: the signature ({', '.join(positional)}; *, {', '.join(keyword)}) does not match the declared "
                f"inputs ({', '.join(inputs)}) and parameters ({', '.join(params)})"
            )
        clash = set(inputs) & set(params)
        if clash or "step" in params or "step" in inputs:
            raise TypeError(f"step {name}: names used twice or reserved: {sorted(clash | ({'step'} & (set(params) | set(inputs))))}")
        if name in _REGISTRY and _REGISTRY[name].func is not func:
            raise TypeError(f"step {name}: registered twice")
        doc = inspect.getdoc(func) or ""
        _REGISTRY[name] = StepSpec(name=name, func=func, produces=produces, doc=doc, inputs=inputs, params=params, takes_progress=takes_progress)
        return func

    return register


def install(modules, hooks: dict, installer=None) -> None:
    """Hand the machinery its step modules (imported module objects, in data-flow order: the step
    reference and :func:`registry` list the steps in it) and the report's ``hooks`` (name -> function,
    every one of :data:`HOOK_NAMES`). ``installer``: a module-level function that does this again
    (the driver's), handed to the processes of a sweep so that they install the same steps."""
    missing = sorted(set(HOOK_NAMES) - set(hooks))
    if missing:
        raise TypeError(f"install: hooks missing: {missing}")
    _INSTALLED.update(modules=tuple(m.__name__ for m in modules), hooks=dict(hooks), installer=installer)


def installer():
    """The function that installed the steps (see :func:`install`), or None."""
    return _INSTALLED["installer"]


def _installed() -> tuple[str, ...]:
    if not _INSTALLED["modules"]:
        from workbench.errors import PipelineError

        raise PipelineError("no pipeline steps are installed: import workbench.driver first (the CLI does)")
    return _INSTALLED["modules"]


def registry() -> dict[str, StepSpec]:
    """Every installed step by name, in data-flow order (see :func:`install`)."""
    modules = _installed()

    def place(spec: StepSpec):  # data-flow order: by module as installed (others after them: a test's own), then by line
        mod = spec.func.__module__
        return (modules.index(mod) if mod in modules else len(modules), mod, spec.func.__code__.co_firstlineno)

    return {s.name: s for s in sorted(_REGISTRY.values(), key=place)}


def report_hook(name: str):
    """The report package's function installed as ``name`` (one of :data:`HOOK_NAMES`)."""
    _installed()
    return _INSTALLED["hooks"][name]


def call_step(name: str, *inputs, **params):
    """Run step ``name`` as a pipeline file would: its declared defaults (optional parameters
    ``None``), overridden by ``params`` (benchmarks and tests call steps this way, so that a new
    parameter reaches them with its default instead of a copied list of every value)."""
    spec = registry()[name]
    unknown = sorted(set(params) - set(spec.params))
    if unknown:
        raise TypeError(f"step {name}: unknown parameters {unknown}")
    missing = sorted(k for k, p in spec.params.items() if p.required and k not in params)
    if missing:
        raise TypeError(f"step {name}: required parameters not given: {missing}")
    kw = {k: p.default for k, p in spec.params.items()}
    kw.update(params)
    return spec.func(*inputs, **kw)


def _module_file(name: str) -> Path | None:
    """The source file of workbench module ``name`` (``None`` if ``name`` is not a module, e.g. a function)."""
    parts = name.split(".")
    if parts[0] != "workbench":
        return None
    base = _PACKAGE_DIR.joinpath(*parts[1:])
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _import_statements(source: str):
    """The import statements of a module's source, anywhere in it (also inside functions), as AST nodes.

    Only the lines that start an import are parsed (continued while a parenthesis is open): a
    whole-module parse costs ~20 ms a module, and a code version reads dozens of them.
    """
    lines = source.splitlines()
    i = 0
    while i < len(lines):
        text = lines[i].strip()
        if text.startswith("import ") or (text.startswith("from ") and " import" in text):
            stmt = text
            while stmt.count("(") > stmt.count(")") and i + 1 < len(lines):
                i += 1
                stmt += " " + lines[i].strip()
            stmt = stmt.split("#", 1)[0].rstrip().rstrip("\\")
            try:
                yield from ast.parse(stmt).body
            except SyntaxError:  # e.g. "import" inside a string: not a statement
                pass
        i += 1


@lru_cache(maxsize=None)
def _imports(name: str) -> tuple[str, ...]:
    """Workbench modules imported anywhere in module ``name`` (and the packages holding them)."""
    path = _module_file(name)
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in _import_statements(path.read_text(encoding="utf-8")):
        if isinstance(node, ast.Import):
            cands = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            cands = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for c in cands:
            parts = c.split(".")
            for i in range(1, len(parts) + 1):
                sub = ".".join(parts[:i])
                if _module_file(sub) is not None:
                    found.add(sub)
    return tuple(sorted(found))


def module_closure(name: str) -> list[str]:
    """``name`` and every workbench module it imports, transitively (sorted), less ``workbench.pipeline``
    (the registry, the runner and the cache run steps; they do not compute their results)."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        m = todo.pop()
        if m in seen or _module_file(m) is None or m == "workbench.pipeline" or m.startswith("workbench.pipeline."):
            continue  # the machinery that runs steps is not part of what they compute
        seen.add(m)
        todo.extend(_imports(m))
    return sorted(seen)


@lru_cache(maxsize=None)
def code_version(spec_name: str) -> str:
    """The code version of a registered step (hex sha256; see the module doc)."""
    from workbench.provenance import package_versions

    spec = registry()[spec_name]
    h = hashlib.sha256()
    for m in module_closure(spec.func.__module__):
        h.update(m.encode() + b"\0" + _module_file(m).read_bytes() + b"\0")
    for k, v in sorted(package_versions().items()):
        h.update(f"{k}={v}\0".encode())
    return h.hexdigest()
