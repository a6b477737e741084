"""Pipeline files (TOML) → a validated :class:`Plan`: steps in run order, parameters resolved.

Everything is checked before anything runs: the TOML itself, unknown keys, unknown step
functions, parameter types and bounds, inputs (files exist; step names exist and produce the
type the input takes), ``--set`` overrides, and cycles. Each problem is a
:class:`~workbench.errors.PipelineError` whose one-line message names the file and the key.

The format is documented in ``pipelines/README.md``.
"""

from __future__ import annotations

import difflib
import hashlib
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from workbench.errors import PipelineError
from workbench.pipeline.schema import SchemaViolation, StepSpec

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")
_TOP_KEYS = ("pipeline", "defaults", "steps")
_PIPELINE_KEYS = ("name", "title", "description")
_STEP_KEYS = ("step", "doc", "params", "inputs", "each")
_EACH_KEYS = ("name", "doc", "inputs")  # in an element of `each`; every other key is a parameter
_REPO = Path(__file__).resolve().parent.parent.parent


@dataclass(frozen=True)
class PlannedStep:
    """One step of a plan: ``inputs`` hold resolved file paths or names of earlier steps."""

    name: str
    spec: StepSpec
    params: dict[str, Any]
    inputs: dict[str, Any]
    doc: str = ""

    def upstream(self) -> list[str]:
        """Names of the steps this one takes values from."""
        out = []
        for key, inp in self.spec.inputs.items():
            if inp.kind == "file":
                continue
            v = self.inputs.get(key)
            out.extend(v if isinstance(v, tuple) else ([v] if v else []))
        return out

    def files(self) -> list[Path]:
        out = []
        for key, inp in self.spec.inputs.items():
            if inp.kind == "file" and self.inputs.get(key) is not None:
                v = self.inputs[key]
                out.extend(v if isinstance(v, tuple) else [v])
        return out


@dataclass(frozen=True)
class Plan:
    """A validated pipeline: ``steps`` in an order where every step comes after its inputs."""

    path: Path
    sha256: str
    name: str
    title: str
    description: str
    steps: list[PlannedStep]
    overrides: tuple[str, ...] = field(default_factory=tuple)
    machine: Path | None = None  # --machine: the machine file that replaced every step's

    def step(self, name: str) -> PlannedStep:
        return next(s for s in self.steps if s.name == name)


def _did_you_mean(word: str, options) -> str:
    close = difflib.get_close_matches(word, sorted(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _unknown_keys(table: dict, allowed, prefix: str, what: str) -> None:
    """``prefix + key`` locates a key, e.g. ``"file.toml: steps.model.params."``."""
    for key in table:
        if key not in allowed:
            raise PipelineError(f"{prefix}{key}: unknown {what}{_did_you_mean(key, allowed)}; expected one of {', '.join(allowed)}")


def _parse_override(text: str) -> tuple[str, str, Any]:
    left, eq, raw = text.partition("=")
    step_name, dot, key = left.strip().partition(".")
    if not eq or not dot or not step_name or not key:
        raise PipelineError(f"--set {text}: expected STEP.KEY=VALUE (e.g. --set model_x.orders=[5,6])")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is a string
    return step_name, key, value


def _machine_file(machine: str | Path | None) -> Path | None:
    """The ``--machine`` file, resolved (None without one); a missing file is a :class:`PipelineError`."""
    machine_file = None
    if machine is not None:  # (whether it is a machine file: the CLI checks, a layer above; a step would say)
        machine_file = Path(machine).expanduser().resolve()
        if not machine_file.is_file():
            raise PipelineError(f"--machine {machine}: no such file")
    return machine_file


def _read_toml(p: Path, where: str) -> tuple[bytes, dict]:
    """The pipeline file's bytes (they are hashed into the plan) and its TOML document."""
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise PipelineError(f"{where}: no such pipeline file") from None
    except IsADirectoryError:
        raise PipelineError(f"{where}: is a directory, not a pipeline file") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{where}: not valid TOML: {exc}") from None
    return raw, doc


def _pipeline_head(doc: dict, p: Path, where: str) -> tuple[dict, str]:
    """The checked top-level keys and ``[pipeline]`` table, and the pipeline's name (default: the file's stem)."""
    _unknown_keys(doc, _TOP_KEYS, f"{where}: ", "top-level key")
    head = doc.get("pipeline", {})
    if not isinstance(head, dict):
        raise PipelineError(f"{where}: pipeline: expected a table [pipeline]")
    _unknown_keys(head, _PIPELINE_KEYS, f"{where}: pipeline.", "key")
    for k in _PIPELINE_KEYS:
        if k in head and not isinstance(head[k], str):
            raise PipelineError(f"{where}: pipeline.{k}: expected a string, found {head[k]!r}")
    name = head.get("name", p.stem)
    if not _NAME.match(name):
        raise PipelineError(f"{where}: pipeline.name: {name!r}: expected letters, digits, '_' or '-' (it names the report folder)")
    return head, name


def _step_tables(doc: dict, where: str) -> tuple[dict, dict[str, str], dict[str, list[str]]]:
    """The ``[steps.NAME]`` tables, groups (``each``) expanded: see :func:`_expand_each`."""
    steps = doc.get("steps")
    if not isinstance(steps, dict) or not steps:
        raise PipelineError(f"{where}: steps: expected at least one step, as a table [steps.NAME] with step = \"FUNCTION\"")
    return _expand_each(steps, where)


def _defaults(doc: dict, known: dict, where: str) -> dict:
    """The checked ``[defaults.FUNCTION]`` tables (``known``: the registered step functions by name)."""
    # [defaults.FUNCTION]: parameters every step of that function takes unless it sets them (a pipeline
    # says a shared setting once); resolved into each step, so its parameters, cache key and
    # provenance are as if written there
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise PipelineError(f"{where}: defaults: expected tables [defaults.FUNCTION] of parameters")
    for fn, table in defaults.items():
        if fn not in known:
            raise PipelineError(f"{where}: defaults.{fn}: unknown step function {fn!r}{_did_you_mean(fn, known)}; `workbench steps` lists them")
        if not isinstance(table, dict):
            raise PipelineError(f"{where}: defaults.{fn}: expected a table of parameters of {fn}")
        _unknown_keys(table, list(known[fn].params), f"{where}: defaults.{fn}.", f"parameter of {fn}")
    return defaults


def _overrides_by_step(overrides, steps: dict, where: str) -> dict[str, list[tuple[str, str, Any]]]:
    """The ``--set`` overrides, parsed, by step: ``(text as given, key, value)``; an unknown step is an error."""
    by_step: dict[str, list[tuple[str, str, Any]]] = {}
    for text in overrides:
        s, k, v = _parse_override(text)
        if s not in steps:
            raise PipelineError(f"--set {text}: no step {s!r} in {where}{_did_you_mean(s, steps)}")
        by_step.setdefault(s, []).append((text, k, v))
    return by_step


@dataclass(frozen=True)
class _PlanContext:
    """What planning one step needs of the whole file: the place for messages (``where``), the base
    of relative paths, the registered functions, the defaults, the overrides by step, each
    expanded step's place (``blame_of``), the groups, every step name, and the ``--machine`` file."""

    where: str
    base: Path
    known: dict
    defaults: dict
    by_step: dict[str, list[tuple[str, str, Any]]]
    blame_of: dict[str, str]
    groups: dict[str, list[str]]
    step_names: dict
    machine_file: Path | None
    machine: str | Path | None


def _step_spec(sname: str, table, key: str, ctx: _PlanContext) -> tuple[str, StepSpec, dict, dict, str]:
    """A step's table checked: its function's name and spec, its ``params`` and ``inputs`` tables
    as written, and the place its parameters are written (``pkey``)."""
    where, known = ctx.where, ctx.known
    if not isinstance(table, dict):
        raise PipelineError(f"{where}: {key}: expected a table [steps.{sname}] with step = \"FUNCTION\"")
    if not _NAME.match(sname):
        raise PipelineError(f"{where}: {key}: step names are letters, digits, '_' or '-', starting with a letter")
    _unknown_keys(table, _STEP_KEYS, f"{where}: {key}.", "key of a step")
    fn = table.get("step")
    if not isinstance(fn, str):
        raise PipelineError(f"{where}: {key}.step: expected the name of a step function (`workbench steps` lists them), found {fn!r}")
    if fn not in known:
        raise PipelineError(f"{where}: {key}.step: unknown step function {fn!r}{_did_you_mean(fn, known)}; `workbench steps` lists them")
    spec = known[fn]
    params_in = table.get("params", {})
    inputs_in = table.get("inputs", {})
    for sub, t in (("params", params_in), ("inputs", inputs_in)):
        if not isinstance(t, dict):
            raise PipelineError(f"{where}: {key}.{sub}: expected a table, found {t!r}")
    if "doc" in table and not isinstance(table["doc"], str):
        raise PipelineError(f"{where}: {key}.doc: expected a string")
    pkey = key if sname in ctx.blame_of else f"{key}.params"  # an element of `each` writes its parameters directly
    _unknown_keys(params_in, list(spec.params), f"{where}: {pkey}.", f"parameter of {fn}")
    _unknown_keys(inputs_in, list(spec.inputs), f"{where}: {key}.inputs.", f"input of {fn}")
    return fn, spec, params_in, inputs_in, pkey


def _values_as_written(sname: str, fn: str, spec: StepSpec, params_in: dict, inputs_in: dict, key: str, pkey: str, ctx: _PlanContext) -> dict[str, tuple[Any, str, Path]]:
    """A step's values as written, each with the place to blame and the base for relative paths:
    the defaults, then its own parameters and inputs, then ``--set``, then ``--machine``."""
    where = ctx.where
    values: dict[str, tuple[Any, str, Path]] = {}
    for k, v in ctx.defaults.get(fn, {}).items():
        values[k] = (v, f"{where}: defaults.{fn}.{k} (for {key})", ctx.base)
    for k, v in params_in.items():
        values[k] = (v, f"{where}: {pkey}.{k}", ctx.base)
    for k, v in inputs_in.items():
        values[k] = (v, f"{where}: {key}.inputs.{k}", ctx.base)
    for text, k, v in ctx.by_step.get(sname, []):
        if k not in spec.params and k not in spec.inputs:
            names = list(spec.params) + list(spec.inputs)
            raise PipelineError(f"--set {text}: step {sname} ({fn}) has no parameter or input {k!r}{_did_you_mean(k, names)}; it has {', '.join(names)}")
        values[k] = (v, f"--set {text}", Path.cwd())
    if ctx.machine_file is not None and "machine" in spec.inputs and spec.inputs["machine"].kind == "file":
        values["machine"] = (str(ctx.machine_file), f"--machine {ctx.machine}", Path.cwd())
    return values


def _resolved_params(spec: StepSpec, values: dict, fn: str, key: str, where: str) -> dict[str, Any]:
    """A step's parameters checked against its spec (defaults where not given)."""
    params: dict[str, Any] = {}
    for k, prm in spec.params.items():
        if k not in values:
            if prm.required:
                raise PipelineError(f"{where}: {key}.params.{k}: missing; {fn} needs {prm.expected()}: {prm.doc}")
            params[k] = prm.check(prm.default) if prm.default is not None else None
            continue
        v, blame, _ = values[k]
        try:
            params[k] = prm.check(v)
        except SchemaViolation as exc:
            raise PipelineError(f"{blame}: {exc}") from None
    return params


def _resolved_item(item, inp, blame: str, base: Path, sname: str, ctx: _PlanContext):
    """One element of an input: a file (resolved path, it must exist) or the name of another step."""
    if not isinstance(item, str):
        raise PipelineError(f"{blame}: expected {inp.expected()}, found {item!r}")
    if inp.kind == "file":
        f = Path(item).expanduser()
        f = f if f.is_absolute() else base / f
        if not f.is_file():
            raise PipelineError(f"{blame}: no such file: {item}" + (f" (looked for {f.resolve()})" if not Path(item).is_absolute() else ""))
        return f.resolve()
    if item in ctx.groups:
        raise PipelineError(f"{blame}: {item!r} is a group of steps (each), not a step: name one of {', '.join(ctx.groups[item])}")
    if item not in ctx.step_names:
        raise PipelineError(f"{blame}: no step named {item!r} in this pipeline{_did_you_mean(item, ctx.step_names)}")
    if item == sname:
        raise PipelineError(f"{blame}: a step cannot take its own output")
    return item


def _resolved_input(k: str, inp, values: dict, sname: str, fn: str, key: str, ctx: _PlanContext):
    """Input ``k`` of a step resolved: a path or step name, a tuple of them (``many``), or its default."""
    where = ctx.where
    if k not in values:
        if inp.required:
            raise PipelineError(f"{where}: {key}.inputs.{k}: missing; {fn} needs {inp.expected()}: {inp.doc}")
        if inp.kind == "file" and inp.default is not None:
            return (_REPO / inp.default).resolve()
        return () if inp.many else None
    v, blame, base = values[k]
    items = v if inp.many else [v]
    if inp.many and not isinstance(v, list):
        raise PipelineError(f"{blame}: expected {inp.expected()}, found {v!r}")
    if inp.many and not v and not inp.optional:
        raise PipelineError(f"{blame}: expected {inp.expected()}, found an empty list")
    resolved = []
    for item in items:
        resolved.append(_resolved_item(item, inp, blame, base, sname, ctx))
    return tuple(resolved) if inp.many else resolved[0]


def _plan_step(sname: str, table, ctx: _PlanContext) -> PlannedStep:
    """One step of the file checked and resolved (its inputs name files or other steps)."""
    key = ctx.blame_of.get(sname, f"steps.{sname}")
    fn, spec, params_in, inputs_in, pkey = _step_spec(sname, table, key, ctx)
    values = _values_as_written(sname, fn, spec, params_in, inputs_in, key, pkey, ctx)
    params = _resolved_params(spec, values, fn, key, ctx.where)
    inputs = {k: _resolved_input(k, inp, values, sname, fn, key, ctx) for k, inp in spec.inputs.items()}
    return PlannedStep(name=sname, spec=spec, params=params, inputs=inputs, doc=table.get("doc", ""))


def _check_edge_types(planned: dict[str, PlannedStep], where: str) -> None:
    """The types along every edge: each input that names a step takes what that step produces."""
    for s in planned.values():
        for k, inp in s.spec.inputs.items():
            if inp.kind == "file":
                continue
            v = s.inputs[k]
            for item in v if isinstance(v, tuple) else ([v] if v else []):
                made = planned[item].spec.produces
                if made != inp.kind:
                    raise PipelineError(
                        f"{where}: steps.{s.name}.inputs.{k}: step {item!r} produces {made}; this input of {s.spec.name} takes {inp.kind}"
                    )


def load_pipeline(path: str | Path, *, overrides: tuple[str, ...] | list[str] = (), machine: str | Path | None = None) -> Plan:
    """Read and validate a pipeline file; ``overrides`` are ``"step.key=value"`` (CLI ``--set``).

    ``machine`` (CLI ``--machine``): a machine file that replaces the ``machine`` input of every
    step that has one, whatever the pipeline or ``--set`` says: the simulated tests, the nominal
    models, the plans and the truth behind the oracle then all come from it (``workbench run``
    checks that it loads before any step runs)."""
    from workbench.pipeline.registry import registry

    machine_file = _machine_file(machine)
    p = Path(path)
    where = str(p)
    raw, doc = _read_toml(p, where)
    head, name = _pipeline_head(doc, p, where)
    steps, blame_of, groups = _step_tables(doc, where)
    known = registry()
    defaults = _defaults(doc, known, where)
    by_step = _overrides_by_step(overrides, steps, where)
    ctx = _PlanContext(where=where, base=p.parent, known=known, defaults=defaults, by_step=by_step, blame_of=blame_of, groups=groups, step_names=steps, machine_file=machine_file, machine=machine)
    planned: dict[str, PlannedStep] = {sname: _plan_step(sname, table, ctx) for sname, table in steps.items()}
    order = _run_order(planned, where)
    _check_edge_types(planned, where)
    return Plan(
        path=p.resolve(),
        sha256=hashlib.sha256(raw).hexdigest(),
        name=name,
        title=head.get("title", name),
        description=head.get("description", ""),
        steps=[planned[n] for n in order],
        overrides=tuple(overrides),
        machine=machine_file,
    )


def _expand_each(steps: dict, where: str) -> tuple[dict, dict[str, str], dict[str, list[str]]]:
    """Steps with ``each`` (a list of inline tables) become one step per element, in its place.

    ``[steps.GROUP]`` with ``step``, shared ``params``/``inputs``/``doc`` and
    ``each = [{ name = "a", KEY = value, inputs = {...} }, ...]``: step ``a`` is the group's table
    with the element's parameters (every key but ``name``, ``doc``, ``inputs``) and inputs laid
    over the shared ones. The group's name is not a step. Returns the expanded steps (file order),
    each expanded step's place for messages (``steps.GROUP.each[i]``), and group -> step names.
    """
    out: dict = {}
    blame_of: dict[str, str] = {}
    groups: dict[str, list[str]] = {}
    for gname, table in steps.items():
        if not (isinstance(table, dict) and "each" in table):
            if gname in out:
                raise PipelineError(f"{where}: steps.{gname}: the name of a step of a group above (each); step names are unique")
            out[gname] = table
            continue
        each = table["each"]
        if not isinstance(each, list) or not each or not all(isinstance(e, dict) for e in each):
            raise PipelineError(f"{where}: steps.{gname}.each: expected a non-empty list of inline tables {{ name = \"STEP\", PARAM = value, ... }}")
        shared = {k: v for k, v in table.items() if k != "each"}
        names = []
        for i, element in enumerate(each):
            at = f"steps.{gname}.each[{i}]"
            name = element.get("name")
            if not isinstance(name, str) or not _NAME.match(name):
                raise PipelineError(f"{where}: {at}.name: expected a step name (letters, digits, '_' or '-', starting with a letter), found {name!r}")
            if name in out or name in steps or name in names:
                raise PipelineError(f"{where}: {at}.name: {name!r} names another step too; step names are unique")
            inputs_el = element.get("inputs", {})
            if not isinstance(inputs_el, dict):
                raise PipelineError(f"{where}: {at}.inputs: expected a table, found {inputs_el!r}")
            params_sh, inputs_sh = shared.get("params", {}), shared.get("inputs", {})
            if not isinstance(params_sh, dict) or not isinstance(inputs_sh, dict):
                raise PipelineError(f"{where}: steps.{gname}: params and inputs are tables")
            step_table = {k: v for k, v in shared.items() if k not in ("params", "inputs")}
            step_table["params"] = {**params_sh, **{k: v for k, v in element.items() if k not in _EACH_KEYS}}
            step_table["inputs"] = {**inputs_sh, **inputs_el}
            if "doc" in element:
                step_table["doc"] = element["doc"]
            out[name] = step_table
            blame_of[name] = at
            names.append(name)
        groups[gname] = names
    return out, blame_of, groups


def _run_order(planned: dict[str, PlannedStep], where: str) -> list[str]:
    """A topological order (file order among independent steps); a cycle is an error naming it."""
    state: dict[str, int] = {}  # 1 visiting, 2 done
    order: list[str] = []

    def visit(n: str, trail: list[str]) -> None:
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cyc = (trail[trail.index(n):] + [n])[::-1]  # in the direction the data would flow
            raise PipelineError(f"{where}: steps: cycle: {' -> '.join(cyc)} (each step's output feeds the next)")
        state[n] = 1
        for up in planned[n].upstream():
            visit(up, trail + [n])
        state[n] = 2
        order.append(n)

    for n in planned:
        visit(n, [])
    return order
