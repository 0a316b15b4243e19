"""Problem files: YAML -> validated :class:`codegen.spec.models.ProblemSpec`.

One schema table (:data:`SCHEMA`, key path -> entry) drives validation, ``--set`` overrides and
the key reference in ``docs/problem-file.md`` (:func:`schema_markdown`). Defaults are not
repeated here: they are read from the dataclasses in :mod:`codegen.spec.models`.

A scenario naming a family (``scenario.generator.family``) is generated during validation
(:mod:`codegen.spec.scenarios`), after the overrides, so a loaded spec is always concrete.

Every problem is reported, not only the first, as ``file:line: key.path: what is wrong`` (or
``--set key=value: key.path: ...`` for an override), collected in a :class:`ProblemFileError`.

Command line: ``python -m codegen.spec.loader FILE [--set K=V ...] [--scenario F]`` prints the
resolved spec as JSON; ``--write-docs docs/problem-file.md`` regenerates the key table.
"""

from __future__ import annotations

import abc
import dataclasses
import difflib
import ipaddress
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from codegen.errors import Issue, ProblemFileError
from codegen.spec import scenarios as _families
from codegen.spec.models import (
    AUTO_THREADS_MIN_AGENTS,
    Cylinder,
    EstimatorSpec,
    GeneratorSpec,
    HorizonSpec,
    InputsSpec,
    ModelSpec,
    NoiseSpec,
    ObstaclesSpec,
    PlantSpec,
    ProblemSpec,
    RandomFamilySpec,
    ReferenceChange,
    ScenarioSpec,
    SeparationSpec,
    ServerSpec,
    SolverSpec,
    SwapFamilySpec,
    WeightsSpec,
    WindSpec,
    grid_positions,
    line_positions,
)

__all__ = [
    "SCHEMA",
    "Issue",
    "ProblemFileError",
    "apply_overrides",
    "load_problem",
    "load_problem_text",
    "load_scenario",
    "load_scenario_text",
    "scenario_from_dict",
    "schema_markdown",
    "spec_from_dict",
    "update_docs",
    "validate_spec",
]

NAME_PATTERN = r"[A-Za-z][A-Za-z0-9_]*"


# --------------------------------------------------------------------------- issues


# Issue and ProblemFileError live in codegen.errors (re-exported here).


# --------------------------------------------------------------------------- located tree


@dataclass
class _Node:
    """A YAML value with the location to blame for it (the line of its key)."""

    kind: str  # "map" (value: dict[str, _Node]), "seq" (list[_Node]), "scalar", "bad"
    value: Any
    loc: str
    order: tuple[int, int]  # (source rank, line): sorts issues in reading order
    tag: str = ""  # scalars: "int", "float", "str", "bool", "null", ...
    raw: str = ""  # scalars: the source text
    quoted: bool = False


_BAD = object()  # parse result of an invalid value (its issue has been recorded)
_YAML_TAG = "tag:yaml.org,2002:"


class _Yaml12Loader(yaml.SafeLoader):
    """PyYAML's safe loader resolving plain scalars by the YAML 1.2 core schema, as editors and
    JSON Schema tools do: ``1e-4`` and ``1.0e6`` are numbers, ``012`` is decimal, ``0o17``
    octal, ``yes``/``on`` and dates are strings, ``1_000`` is a string (YAML 1.1 differs)."""

    yaml_implicit_resolvers: dict = {}


for _tag, _regexp, _first in (
    ("null", r"^(?:~|null|Null|NULL|)$", "~nN"),
    ("bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    ("int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    (
        "float",
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
        r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$",
        "-+.0123456789",
    ),
    ("merge", r"^(?:<<)$", "<"),
):
    _Yaml12Loader.add_implicit_resolver(
        _YAML_TAG + _tag, re.compile(_regexp), list(_first) + ([""] if _tag == "null" else [])
    )


class _Yaml12Constructor(yaml.constructor.SafeConstructor):
    """Numbers as YAML 1.2 reads them (decimal ``012``, ``0o`` octal, no ``_`` or ``:``)."""

    def construct_yaml_int(self, node: Any) -> int:
        text = str(self.construct_scalar(node))
        if text.startswith(("0o", "0x")):
            return int(text[2:], 8 if text[1] == "o" else 16)
        return int(text, 10)

    def construct_yaml_float(self, node: Any) -> float:
        text = str(self.construct_scalar(node))
        low = text.lower()
        if low.endswith((".inf", ".nan")):
            return {".inf": math.inf, "+.inf": math.inf, "-.inf": -math.inf}.get(low, math.nan)
        return float(text)


_Yaml12Constructor.add_constructor(  # type: ignore[type-var]
    _YAML_TAG + "int", _Yaml12Constructor.construct_yaml_int
)
_Yaml12Constructor.add_constructor(  # type: ignore[type-var]
    _YAML_TAG + "float", _Yaml12Constructor.construct_yaml_float
)


class _Ctx:
    """Issue collector plus the values other sections depend on."""

    def __init__(
        self,
        agents: int | None = None,
        capacity: int | None = None,
        separation: SeparationSpec | None = None,
        obstacles: ObstaclesSpec | None = None,
    ):
        self.agents = agents
        self.capacity = capacity
        self.separation = separation  # scenario families need these two
        self.obstacles = obstacles
        self._issues: list[tuple[tuple[int, int], int, Issue]] = []

    def add(self, where: _Node | tuple[str, tuple[int, int]], path: str, message: str) -> None:
        loc, order = (where.loc, where.order) if isinstance(where, _Node) else where
        self._issues.append((order, len(self._issues), Issue(loc, path, message)))

    def raise_if_any(self) -> None:
        if self._issues:
            raise ProblemFileError([i for _, _, i in sorted(self._issues, key=lambda t: t[:2])])


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _compose(
    text: str, source: str, rank: int, ctx: _Ctx, path: str = "", fixed_loc: str | None = None
) -> Any:
    """Parse YAML text into a located tree (None for an empty document, _BAD on error)."""
    try:
        root = yaml.compose(text, Loader=_Yaml12Loader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        line = mark.line + 1 if mark is not None else 1
        ctx.add(
            (fixed_loc or f"{source}:{line}", (rank, line)),
            path,
            f"YAML syntax error: {e.problem or e.context or e}",
        )
        return _BAD
    except yaml.YAMLError as e:
        ctx.add((fixed_loc or f"{source}:1", (rank, 1)), path, f"YAML error: {e}")
        return _BAD
    if root is None:
        return None
    constructor = _Yaml12Constructor()

    def where(mark: Any) -> tuple[str, tuple[int, int]]:
        line = mark.line + 1
        return fixed_loc or f"{source}:{line}", (rank, line)

    def conv(node: Any, path: str, stack: frozenset[int]) -> _Node:
        loc, order = where(node.start_mark)
        if id(node) in stack:
            ctx.add((loc, order), path, "recursive YAML alias")
            return _Node("bad", None, loc, order)
        inner = stack | {id(node)}
        if isinstance(node, yaml.ScalarNode):
            try:
                value = constructor.construct_object(node, deep=True)
            except yaml.YAMLError as e:
                ctx.add((loc, order), path, f"cannot read value: {getattr(e, 'problem', e)}")
                return _Node("bad", None, loc, order)
            tag = node.tag[len(_YAML_TAG) :] if node.tag.startswith(_YAML_TAG) else node.tag
            return _Node(
                "scalar", value, loc, order, tag, str(node.value), node.style in ("'", '"')
            )
        if node.tag not in (_YAML_TAG + "map", _YAML_TAG + "seq"):
            ctx.add((loc, order), path, f"unsupported YAML tag {node.tag}")
            return _Node("bad", None, loc, order)
        if isinstance(node, yaml.SequenceNode):
            items = [conv(v, f"{path}[{i}]", inner) for i, v in enumerate(node.value)]
            return _Node("seq", items, loc, order)
        try:
            constructor.flatten_mapping(node)  # resolve YAML merge keys (<<)
        except yaml.YAMLError as e:
            ctx.add((loc, order), path, f"cannot merge: {getattr(e, 'problem', e)}")
            return _Node("bad", None, loc, order)
        out: dict[str, _Node] = {}
        for knode, vnode in node.value:
            kloc, korder = where(knode.start_mark)
            if not isinstance(knode, yaml.ScalarNode):
                ctx.add((kloc, korder), path, "keys must be plain names")
                continue
            key = str(knode.value)
            if key in out:
                ctx.add((kloc, korder), _join(path, key), f"duplicate key '{key}'")
                continue
            child = conv(vnode, _join(path, key), inner)
            child.loc, child.order = kloc, korder  # blame the key's line
            out[key] = child
        return _Node("map", out, loc, order)

    return conv(root, path, frozenset())


def _from_python(obj: Any, loc: str, order: tuple[int, int]) -> _Node:
    """Located tree of plain Python data (e.g. ``ProblemSpec.to_dict()``)."""
    if isinstance(obj, dict):
        return _Node(
            "map", {str(k): _from_python(v, loc, order) for k, v in obj.items()}, loc, order
        )
    if isinstance(obj, (list, tuple)):
        return _Node("seq", [_from_python(v, loc, order) for v in obj], loc, order)
    tag = {bool: "bool", int: "int", float: "float", str: "str", type(None): "null"}.get(
        type(obj), type(obj).__name__
    )
    raw = "null" if obj is None else str(obj).lower() if isinstance(obj, bool) else str(obj)
    return _Node("scalar", obj, loc, order, tag, raw, isinstance(obj, str))


def _is_null(node: _Node | None) -> bool:
    return node is not None and node.kind == "scalar" and node.tag == "null"


def _describe(node: _Node) -> str:
    if node.kind == "map":
        return "a mapping"
    if node.kind == "seq":
        return "a list"
    return {
        "null": "null",
        "bool": f"boolean {node.raw}",
        "str": f"string '{node.raw}'",
        "int": f"integer {node.raw}",
        "float": f"number {node.raw}",
    }.get(node.tag, f"{node.tag} {node.raw}")


def _fmt(v: float | int) -> str:
    return repr(v)


def _unknown_key(key: str, valid: Sequence[str], elsewhere: Sequence[str] = ()) -> str:
    for name in valid:
        if name.lower() == key.lower():
            return f"unknown key '{key}'; did you mean '{name}'?"
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.6)
    if close:
        return f"unknown key '{key}'; did you mean '{close[0]}'?"
    if elsewhere:
        return f"unknown key '{key}' here; did you mean '{elsewhere[0]}'?"
    return f"unknown key '{key}' (valid keys: {', '.join(valid)})"


# --------------------------------------------------------------------------- value types


class _Type(abc.ABC):
    """A leaf value type: ``name`` documents it, ``parse`` validates and converts a node."""

    name = "value"

    @abc.abstractmethod
    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        """The converted value, or _BAD after reporting the issue in ctx."""


def _bounds_text(gt: Any, ge: Any, lt: Any, le: Any) -> str:
    parts = [
        f"{op} {_fmt(v)}"
        for op, v in ((">", gt), (">=", ge), ("<", lt), ("<=", le))
        if v is not None
    ]
    return ", ".join(parts)


def _check_bounds(v: float, gt: Any, ge: Any, lt: Any, le: Any) -> str | None:
    for op, bound, ok in (
        (">", gt, lambda: v > gt),
        (">=", ge, lambda: v >= ge),
        ("<", lt, lambda: v < lt),
        ("<=", le, lambda: v <= le),
    ):
        if bound is not None and not ok():
            return f"must be {op} {_fmt(bound)}, got {_fmt(v)}"
    return None


class Float(_Type):
    """A finite number; an integer is accepted (``1e-4`` is one too: YAML 1.2 scalars)."""

    def __init__(
        self,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ):
        self.bounds = (gt, ge, lt, le)
        b = _bounds_text(*self.bounds)
        self.name = f"float {b}" if b else "float"

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        v: float | None = None
        if node.kind == "scalar" and node.tag in ("int", "float"):
            v = float(node.value)
        if v is None:
            ctx.add(node, path, f"expected a number, got {_describe(node)}")
            return _BAD
        if not math.isfinite(v):
            ctx.add(node, path, f"must be finite, got {node.raw}")
            return _BAD
        err = _check_bounds(v, *self.bounds)
        if err:
            ctx.add(node, path, err)
            return _BAD
        return v


class Int(_Type):
    """An integer (a boolean or a float such as 5.0 is rejected)."""

    def __init__(self, ge: int | None = None, le: int | None = None):
        self.bounds = (None, ge, None, le)
        if ge is not None and le is not None:
            self.name = f"int in {ge}..{le}"
        else:
            b = _bounds_text(*self.bounds)
            self.name = f"int {b}" if b else "int"

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if not (node.kind == "scalar" and node.tag == "int"):
            ctx.add(node, path, f"expected an integer, got {_describe(node)}")
            return _BAD
        err = _check_bounds(node.value, *self.bounds)
        if err:
            ctx.add(node, path, err)
            return _BAD
        return int(node.value)


class Str(_Type):
    """A string, optionally matching a regular expression."""

    def __init__(self, pattern: str | None = None):
        self.pattern = pattern
        self.name = f"string matching `{pattern}`" if pattern else "non-empty string"

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if not (node.kind == "scalar" and node.tag == "str"):
            ctx.add(node, path, f"expected a string, got {_describe(node)}")
            return _BAD
        s = node.value
        if self.pattern and not re.fullmatch(self.pattern, s):
            ctx.add(
                node,
                path,
                f"must match {self.pattern} (a letter, then letters, digits or _), got '{s}'",
            )
            return _BAD
        if not s:
            ctx.add(node, path, "must not be empty")
            return _BAD
        return s


class Choice(_Type):
    """One of a fixed set of strings."""

    def __init__(self, *choices: str):
        self.choices = choices
        self.name = "one of " + ", ".join(f"`{c}`" for c in choices)

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if not (node.kind == "scalar" and node.tag == "str"):
            ctx.add(node, path, f"expected one of {', '.join(self.choices)}, got {_describe(node)}")
            return _BAD
        if node.value not in self.choices:
            close = difflib.get_close_matches(node.value, self.choices, n=1, cutoff=0.5)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            ctx.add(
                node,
                path,
                f"unknown value '{node.value}'{hint} (one of: {', '.join(self.choices)})",
            )
            return _BAD
        return node.value


class IPAddress(_Type):
    """An IPv4 or IPv6 literal, stored in canonical form."""

    name = "IPv4 or IPv6 address"

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if node.kind != "scalar" or node.tag == "null":
            ctx.add(node, path, f"expected an IP address, got {_describe(node)}")
            return _BAD
        try:
            return str(ipaddress.ip_address(node.raw.strip()))
        except ValueError:
            ctx.add(
                node,
                path,
                f"not a valid IPv4 or IPv6 address: '{node.raw}' (use a literal"
                " such as 127.0.0.1, 0.0.0.0 or ::1, not a host name)",
            )
            return _BAD


class Bool(_Type):
    """true or false (not 0/1, not a string)."""

    name = "bool"

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if not (node.kind == "scalar" and node.tag == "bool"):
            ctx.add(node, path, f"expected true or false, got {_describe(node)}")
            return _BAD
        return bool(node.value)


class Nullable(_Type):
    """``null`` or a value of the inner type."""

    def __init__(self, inner: _Type):
        self.inner = inner
        self.name = f"null or {inner.name}"

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        return None if _is_null(node) else self.inner.parse(node, path, ctx)


class Vec(_Type):
    """A list of exactly ``n`` values of one type."""

    def __init__(self, n: int, item: _Type, nonzero: bool = False):
        self.n, self.item, self.nonzero = n, item, nonzero
        base, _, bounds = item.name.partition(" ")
        self.name = f"{base}[{n}]" + (f", each {bounds}" if bounds else "")

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if node.kind != "seq":
            ctx.add(node, path, f"expected a list of {self.n} values, got {_describe(node)}")
            return _BAD
        ok = True
        if len(node.value) != self.n:
            ctx.add(node, path, f"expected {self.n} values, got {len(node.value)}")
            ok = False
        items = [self.item.parse(el, f"{path}[{i}]", ctx) for i, el in enumerate(node.value)]
        if not ok or any(v is _BAD for v in items):
            return _BAD
        if self.nonzero and not any(items):
            ctx.add(node, path, "must not be all zeros")
            return _BAD
        return tuple(items)


_POINT = Vec(3, Float())
_LINE_DEFAULTS = {"axis": (0.0, 1.0, 0.0), "spacing": 0.5}
_GRID_DEFAULTS: dict[str, Any] = {"spacing": 0.5, "columns": None}


class PositionsType(_Type):
    """One [x, y, z] per agent: an explicit list, ``{line: {center, axis, spacing}}`` or
    ``{grid: {center, spacing, columns}}``."""

    name = "positions"
    _parts = {"center": _POINT, "axis": Vec(3, Float(), nonzero=True), "spacing": Float(gt=0)}
    _grid_parts = {"center": _POINT, "spacing": Float(gt=0), "columns": Nullable(Int(ge=1))}
    _generators = {"line": (_parts, _LINE_DEFAULTS), "grid": (_grid_parts, _GRID_DEFAULTS)}

    def parse(self, node: _Node, path: str, ctx: _Ctx) -> Any:
        if node.kind == "bad":
            return _BAD
        if node.kind == "seq":
            points = [_POINT.parse(el, f"{path}[{i}]", ctx) for i, el in enumerate(node.value)]
            if ctx.agents is not None and len(points) != ctx.agents:
                ctx.add(
                    node,
                    path,
                    f"expected {ctx.agents} positions (one [x, y, z] per agent,"
                    f" agents = {ctx.agents}), got {len(points)}",
                )
                return _BAD
            if ctx.agents is None or any(p is _BAD for p in points):
                return _BAD
            return tuple(points)
        if node.kind != "map":
            ctx.add(
                node,
                path,
                "expected a list of [x, y, z] positions or a {line: ...} / {grid: ...} "
                f"generator, got {_describe(node)}",
            )
            return _BAD
        ok = True
        for key, child in node.value.items():
            if key not in self._generators:
                ctx.add(child, _join(path, key), _unknown_key(key, list(self._generators)))
                ok = False
        kinds = [k for k in self._generators if k in node.value]
        if len(kinds) != 1:
            ctx.add(node, path, "a position generator needs exactly one of the keys 'line', 'grid'")
            return _BAD
        kind = kinds[0]
        parts, defaults = self._generators[kind]
        gen = node.value[kind]
        lpath = _join(path, kind)
        if gen.kind != "map":
            ctx.add(gen, lpath, f"expected a mapping with {', '.join(parts)}, got {_describe(gen)}")
            return _BAD
        for key, child in gen.value.items():
            if key not in parts:
                ctx.add(child, _join(lpath, key), _unknown_key(key, list(parts)))
                ok = False
        vals: dict[str, Any] = {}
        for key, typ in parts.items():
            if key in gen.value:
                vals[key] = typ.parse(gen.value[key], _join(lpath, key), ctx)
            elif key in defaults:
                vals[key] = defaults[key]
            else:
                ctx.add(gen, _join(lpath, key), "required key is missing")
                vals[key] = _BAD
        if not ok or ctx.agents is None or any(v is _BAD for v in vals.values()):
            return _BAD
        if kind == "grid":
            return grid_positions(vals["center"], vals["spacing"], vals["columns"], ctx.agents)
        return line_positions(vals["center"], vals["axis"], vals["spacing"], ctx.agents)


# --------------------------------------------------------------------------- the schema


@dataclass(frozen=True)
class Leaf:
    """A key holding a value of ``type``; its default comes from the dataclass field."""

    type: _Type
    doc: str


@dataclass(frozen=True)
class Section:
    """A mapping of keys that becomes dataclass ``cls``."""

    cls: type
    doc: str


@dataclass(frozen=True)
class Items:
    """A list of mappings, each becoming dataclass ``cls``; item keys are ``path[].key``."""

    cls: type
    doc: str
    min_items: int = 0


F_POS, F_NONNEG = Float(gt=0), Float(ge=0)
_POSITIONS = PositionsType()
_RANGE, _BAND, _SIZES = Vec(2, Float()), Vec(2, F_NONNEG), Vec(2, F_POS)  # [min, max]
_COUNTS, _FRACTIONS = Vec(2, Int(ge=0)), Vec(2, Float(ge=0, le=1))

#: The one table: key path -> entry, in dataclass field order.
SCHEMA: dict[str, Leaf | Section | Items] = {
    "name": Leaf(Str(NAME_PATTERN), "Problem name; names the generated crate and artefacts."),
    "agents": Leaf(Int(ge=1), "Number of agents Na."),
    "horizon": Section(HorizonSpec, "Prediction horizon."),
    "horizon.N": Leaf(Int(ge=1), "Prediction steps (horizon length N * ts seconds)."),
    "horizon.ts": Leaf(F_POS, "Sampling time (forward Euler step and controller period), s."),
    "model": Section(ModelSpec, "MAV model, the same for every agent."),
    "model.g": Leaf(F_POS, "Gravitational acceleration, m/s^2."),
    "model.tau_phi": Leaf(F_POS, "Roll time constant, s."),
    "model.tau_theta": Leaf(F_POS, "Pitch time constant, s."),
    "model.K_phi": Leaf(F_POS, "Roll gain."),
    "model.K_theta": Leaf(F_POS, "Pitch gain."),
    "model.damping": Leaf(Vec(3, F_NONNEG), "Linear drag [Ax, Ay, Az], 1/s."),
    "weights": Section(
        WeightsSpec,
        "Diagonal cost weights. State order [px, py, pz, vx, vy, vz,"
        " phi, theta]; input order [T, phi_ref, theta_ref].",
    ),
    "weights.Qx": Leaf(Vec(8, F_NONNEG), "State tracking weight, stages j = 0..N-1."),
    "weights.Qu": Leaf(Vec(3, F_NONNEG), "Input tracking weight (towards inputs.reference)."),
    "weights.Qdu": Leaf(Vec(3, F_NONNEG), "Input change weight on u_j - u_{j-1}."),
    "weights.Qn": Leaf(
        Nullable(Vec(8, F_NONNEG)), "Terminal state weight (j = N); null: same as Qx."
    ),
    "inputs": Section(InputsSpec, "Input box (hard, by projection) and rate limits (penalised)."),
    "inputs.min": Leaf(
        Vec(3, Float()),
        "Lower input bounds [T (m/s^2), phi_ref (rad), theta_ref (rad)]; each below inputs.max.",
    ),
    "inputs.max": Leaf(Vec(3, Float()), "Upper input bounds."),
    "inputs.rate_max": Leaf(Vec(2, F_POS), "Largest change per step of [phi_ref, theta_ref], rad."),
    "inputs.reference": Leaf(
        Nullable(Vec(3, Float())), "Input reference u_ref; null: hover [model.g, 0, 0]."
    ),
    "separation": Section(SeparationSpec, "Agent-agent separation cylinder."),
    "separation.r_safety": Leaf(F_POS, "Horizontal safety distance between agents, m."),
    "separation.half_height": Leaf(F_POS, "Vertical half-height L of the separation cylinder, m."),
    "separation.margin": Leaf(F_NONNEG, "Back-off added to r_safety when planning, m."),
    "separation.vertical_margin": Leaf(
        F_NONNEG,
        "Back-off added to the half-height L when planning (the cylinder's vertical edge), m.",
    ),
    "separation.recovery": Leaf(
        Nullable(Float(gt=0)),
        "Adaptive margins (opt-in; docs/solver.md): a pair that noise pushed inside the"
        " planning cylinder plans to win the margins back at this fraction of the vehicles'"
        " best effort (never asked to beat its coast over the first states), and a pair whose"
        " set-points lie inside the margins plans with at most the clearance they leave"
        " (separation.target_share of it); null: fixed margins.",
    ),
    "separation.target_share": Leaf(
        Float(gt=0, le=1),
        "Adaptive margins only: a pair whose set-points are closer than r_safety + margin plans"
        " with this share of their clearance as its margin; below 1 the rest is slack at the"
        " set-points (better tracking, less protection against noise).",
    ),
    "separation.soft_weight": Leaf(
        Nullable(F_POS),
        "Soft margins (docs/solver.md): only separation.hard_share of both margins is a hard"
        " constraint; a pair inside the rest of the planning cylinder costs soft_weight per"
        " metre of depth (smoothed below separation.soft_smoothing) at every predicted state:"
        " an exact penalty, so the plan keeps the margins whenever it can, and where the noise"
        " makes them unreachable the solve still converges. Opt-in: PANOC can stop early at"
        " the price's steep corner (a stale plan). null: hard margins.",
    ),
    "separation.hard_share": Leaf(
        Float(ge=0, le=1),
        "Soft margins only: the share of separation.margin and separation.vertical_margin"
        " that stays a hard constraint (0: the hard cylinder is the true one).",
    ),
    "separation.soft_smoothing": Leaf(
        F_POS,
        "Soft margins only: below this depth (m) their cost is soft_weight * depth^2 /"
        " (2 soft_smoothing), beyond it soft_weight * (depth - soft_smoothing / 2).",
    ),
    "obstacles": Section(ObstaclesSpec, "Cylinder obstacles (run-time parameters)."),
    "obstacles.capacity": Leaf(
        Int(ge=0), "Obstacle slots M in p (fixed at build time); an unused slot has r = 0."
    ),
    "obstacles.margin": Leaf(F_NONNEG, "Added to every active obstacle radius when planning, m."),
    "solver": Section(SolverSpec, "Outer loop around PANOC and its limits."),
    "solver.method": Leaf(
        Choice("penalty", "alm"),
        "`penalty`: the paper's quadratic penalty method; `alm`: augmented Lagrangian.",
    ),
    "solver.initial_penalty": Leaf(F_POS, "Penalty c of the first outer iteration."),
    "solver.penalty_update_factor": Leaf(
        Float(gt=1), "c is multiplied by this after each outer iteration."
    ),
    "solver.max_penalty": Leaf(
        Nullable(F_POS),
        "Largest penalty c; null: no cap (the paper). "
        "Keeps inner problems well conditioned when a "
        "constraint cannot be met.",
    ),
    "solver.max_outer_iterations": Leaf(
        Int(ge=1), "Outer iterations (the paper: 4; 5 for the crossing)."
    ),
    "solver.max_inner_iterations": Leaf(Int(ge=1), "PANOC iterations per inner problem."),
    "solver.max_gradient_evaluations": Leaf(
        Nullable(Int(ge=1)),
        "Work budget per solve in gradient evaluations (a deterministic bound, unlike "
        "max_time_ms); null: none.",
    ),
    "solver.tolerance": Leaf(F_POS, "PANOC tolerance on the fixed-point residual."),
    "solver.initial_tolerance": Leaf(
        Nullable(F_POS), "Tolerance of the first inner problem; null: solver.tolerance."
    ),
    "solver.stationarity_tolerance": Leaf(
        Nullable(F_POS),
        "PANOC also needs ||r||_inf / gamma (the projected gradient) below this to stop; "
        "null: ||r||_inf alone (OpEn's test).",
    ),
    "solver.cap_stationarity_tolerance": Leaf(
        Nullable(F_POS),
        "The same test for the inner problems at the penalty cap (c = max_penalty) only; "
        "null: off.",
    ),
    "solver.infeasibility_tolerance": Leaf(
        F_POS, "Outer loop stops when ||F(z)||_inf is below this."
    ),
    "solver.lbfgs_memory": Leaf(Int(ge=1), "L-BFGS memory."),
    "solver.max_time_ms": Leaf(
        Nullable(F_POS), "Time limit per solve, ms; null: no limit (benchmarks)."
    ),
    "solver.threads": Leaf(
        Nullable(Int(ge=1, le=64)),
        "Threads per solver (the build's default; servers, the C ABI and the in-process "
        "binding can override it); null: 2 from "
        f"{AUTO_THREADS_MIN_AGENTS} agents if the machine has 2 cores, else 1. "
        "Results are bit-identical for any number.",
    ),
    "solver.scaling": Leaf(
        Choice("none", "normalized"),
        "`normalized`: scale the constraint families alike (same sets).",
    ),
    "solver.warm_start_duals": Leaf(
        Bool(), "Start each solve from the previous solve's multipliers (shifted) and penalty."
    ),
    "solver.unreachable_ratio": Leaf(
        Nullable(Float(gt=0, lt=1)),
        "A term still violated after a penalty increase shrank it "
        "by less than this ratio is unreachable (e.g. fixed by x0): "
        "it stays penalised but stops counting for convergence; "
        "null: never (the paper).",
    ),
    "estimator": Section(
        EstimatorSpec,
        "Disturbance observer for offset-free tracking (d in p's disturbance block).",
    ),
    "estimator.enabled": Leaf(
        Bool(), "Run the observer in closed loops and send its estimate; false: send d = 0."
    ),
    "estimator.disturbance_std": Leaf(
        F_POS, "Random-walk std of the acceleration offset d per step, m/s^2 (speed of the filter)."
    ),
    "estimator.residual_std": Leaf(
        F_POS, "Std of the one-step acceleration residual (measurement noise / Ts), m/s^2."
    ),
    "estimator.initial_std": Leaf(F_POS, "Std of d before the first update, m/s^2."),
    "estimator.limit": Leaf(F_POS, "Clamp of |d| per axis, m/s^2."),
    "server": Section(ServerSpec, "TCP server of the generated crate."),
    "server.ip": Leaf(IPAddress(), "Address to bind."),
    "server.port": Leaf(Int(ge=1, le=65535), "TCP port."),
    "server.max_request_bytes": Leaf(Int(ge=1), "Largest accepted request, bytes."),
    "server.read_timeout_ms": Leaf(Int(ge=1), "Read timeout per request, ms."),
    "server.token": Leaf(Nullable(Str()), "Shared secret clients must send; null: none."),
    "scenario": Section(ScenarioSpec, "Closed-loop simulation; null or absent: none."),
    "scenario.duration": Leaf(F_POS, "Simulated time, s."),
    "scenario.start": Leaf(_POSITIONS, "Start positions; agents start at rest, level."),
    "scenario.references": Items(
        ReferenceChange, "Position reference schedule, sorted by `at`, the first at 0.", min_items=1
    ),
    "scenario.references[].at": Leaf(F_NONNEG, "Time from which this reference applies, s."),
    "scenario.references[].positions": Leaf(
        _POSITIONS, "Reference position of every agent (zero velocity and attitude)."
    ),
    "scenario.seed": Leaf(Int(ge=0), "Seed of the plant noise."),
    "scenario.noise": Section(NoiseSpec, "Standard deviations of the Gaussian plant noise."),
    "scenario.noise.position": Leaf(F_NONNEG, "Position noise, m."),
    "scenario.noise.velocity": Leaf(F_NONNEG, "Velocity noise, m/s."),
    "scenario.noise.attitude": Leaf(F_NONNEG, "Roll and pitch noise, rad."),
    "scenario.obstacles": Items(
        Cylinder, "Cylinders present in the run (at most obstacles.capacity)."
    ),
    "scenario.obstacles[].center": Leaf(_POINT, "Centre [ox, oy, oz], m."),
    "scenario.obstacles[].radius": Leaf(F_POS, "Radius r, m."),
    "scenario.obstacles[].height": Leaf(F_POS, "Height l, m (extends l/2 above and below oz)."),
    "scenario.outer_iterations": Leaf(
        Nullable(Int(ge=1)), "Overrides solver.max_outer_iterations in this run; null: no."
    ),
    "scenario.generator": Section(
        GeneratorSpec,
        "A scenario family that generates `start`, "
        "`references`, `obstacles` and `duration` "
        "(docs/simulation.md#scenario-families); null or absent: none.",
    ),
    "scenario.generator.family": Leaf(
        Nullable(Choice(*_families.FAMILIES)),
        "`random` or `swap`: generate the scenario (then leave "
        "start, references, obstacles and duration out); null: "
        "the knobs below only serve `--scenario FAMILY:SEED`.",
    ),
    "scenario.generator.seed": Leaf(
        Int(ge=0), "Layout seed: picks the layout only (the noise has `scenario.seed`)."
    ),
    "scenario.generator.random": Section(
        RandomFamilySpec, "Knobs of `random:SEED`: random starts, targets and cylinders in an area."
    ),
    "scenario.generator.random.x": Leaf(
        _RANGE, "x range [min, max] of starts, targets and cylinder centres, m."
    ),
    "scenario.generator.random.y": Leaf(_RANGE, "y range [min, max], m."),
    "scenario.generator.random.altitude": Leaf(
        _BAND, "Altitude band [min, max] of starts and targets, m."
    ),
    "scenario.generator.random.cylinders": Leaf(
        _COUNTS, "Number of cylinders [min, max], clipped to obstacles.capacity."
    ),
    "scenario.generator.random.cylinder_radius": Leaf(_SIZES, "Cylinder radius range, m."),
    "scenario.generator.random.cylinder_height": Leaf(
        _SIZES, "Cylinder height range, m; centred on the middle of the band."
    ),
    "scenario.generator.random.spacing": Leaf(
        F_POS,
        "Least horizontal distance between two "
        "starts, and between two targets (at least "
        "the separation planning radius); also "
        "between cylinder surfaces, m.",
    ),
    "scenario.generator.random.clearance": Leaf(
        F_NONNEG,
        "Least horizontal distance of a "
        "start or target from a cylinder "
        "surface (at least obstacles.margin), "
        "m.",
    ),
    "scenario.generator.random.duration": Leaf(
        Nullable(F_POS),
        "Simulated time, s; null: 6 s + 1 s per metre of the longest start-target leg.",
    ),
    "scenario.generator.swap": Section(
        SwapFamilySpec,
        "Knobs of `swap:SEED`: antipodal swaps "
        "through the centre of a circle on two flight levels.",
    ),
    "scenario.generator.swap.radius": Leaf(
        _SIZES, "Circle radius range, m; its min is raised to fit the agents `spacing` apart."
    ),
    "scenario.generator.swap.altitude": Leaf(
        _BAND, "Band [min, max] both flight levels lie in, m."
    ),
    "scenario.generator.swap.level_gap": Leaf(
        Nullable(F_NONNEG),
        "Nominal height between the two levels, m; null: separation.half_height.",
    ),
    "scenario.generator.swap.level_jitter": Leaf(
        F_NONNEG, "The gap is drawn uniformly from level_gap +- this, m."
    ),
    "scenario.generator.swap.spacing": Leaf(
        F_POS,
        "Least horizontal distance between "
        "neighbours on the circle (at least the "
        "separation planning radius), m.",
    ),
    "scenario.generator.swap.cylinders": Leaf(
        _COUNTS, "Number of cylinders [min, max], clipped to obstacles.capacity."
    ),
    "scenario.generator.swap.cylinder_radius": Leaf(_SIZES, "Cylinder radius range, m."),
    "scenario.generator.swap.cylinder_height": Leaf(_SIZES, "Cylinder height range, m."),
    "scenario.generator.swap.cylinder_offset": Leaf(
        _FRACTIONS,
        "Distance of a cylinder axis from the centre, as a fraction of the circle radius.",
    ),
    "scenario.generator.swap.clearance": Leaf(
        F_NONNEG,
        "Least horizontal distance of the "
        "centre, every start and every target "
        "from a cylinder surface (at least "
        "obstacles.margin), m.",
    ),
    "scenario.generator.swap.duration": Leaf(
        Nullable(F_POS), "Simulated time, s; null: 6 s + 1 s per metre of the diameter."
    ),
    "scenario.description": Leaf(
        Nullable(Str()), "One line for logs and reports; null: none, or the generator's."
    ),
    "scenario.plant": Section(
        PlantSpec, "What the loop flies (docs/plant.md): plant, noise mode, delay, wind."
    ),
    "scenario.plant.name": Leaf(
        Choice("model", "rotorpy"),
        "`model`: the prediction model (forward Euler); `rotorpy`: rotorpy's quadrotor "
        "(optional extra `cnmpc-gen[rotorpy]`).",
    ),
    "scenario.plant.vehicle": Leaf(
        Choice("hummingbird", "crazyflie"), "rotorpy vehicle (ignored by the model plant)."
    ),
    "scenario.plant.noise_mode": Leaf(
        Nullable(Choice("process", "measurement", "none")),
        "`process`: scenario.noise added to the state every step; `measurement`: added to "
        "what the controller sees only; null: process on the model, measurement on rotorpy.",
    ),
    "scenario.plant.delay": Leaf(
        F_NONNEG, "Actuation delay, s (< horizon.ts): the previous input holds this long."
    ),
    "scenario.plant.delay_solve": Leaf(
        Bool(), "Add each step's measured solve time (round trip) to the delay."
    ),
    "scenario.plant.inner_dt": Leaf(
        Float(gt=0, le=0.01), "rotorpy integration step inside each period, s."
    ),
    "scenario.plant.integrator": Leaf(
        Choice("rk4", "rk45"),
        "rotorpy integrator per inner step: `rk4` (fixed step, fast) or `rk45` "
        "(rotorpy's own Multirotor.step, scipy's adaptive RK45).",
    ),
    "scenario.plant.wind": Section(WindSpec, "Wind profile, world frame (rotorpy and model)."),
    "scenario.plant.wind.kind": Leaf(
        Choice("none", "constant", "sinusoid", "ladder"),
        "`constant`: velocity; `sinusoid`: velocity + amplitude sin(2 pi frequency "
        "(t + phase)); `ladder`: steps levels from min to max, each held duration s.",
    ),
    "scenario.plant.wind.velocity": Leaf(_POINT, "Mean wind [wx, wy, wz], m/s."),
    "scenario.plant.wind.amplitude": Leaf(Vec(3, F_NONNEG), "Gust amplitude per axis, m/s."),
    "scenario.plant.wind.frequency": Leaf(Vec(3, F_NONNEG), "Gust frequency per axis, Hz."),
    "scenario.plant.wind.phase": Leaf(_POINT, "Gust phase offset per axis, s."),
    "scenario.plant.wind.min": Leaf(_POINT, "Ladder: lowest level per axis, m/s."),
    "scenario.plant.wind.max": Leaf(_POINT, "Ladder: highest level per axis (>= min), m/s."),
    "scenario.plant.wind.duration": Leaf(Vec(3, F_POS), "Ladder: time a level is held, s."),
    "scenario.plant.wind.steps": Leaf(Vec(3, Int(ge=1)), "Ladder: number of levels per axis."),
}


def _parent(path: str) -> str:
    head, _, _ = path.rpartition(".")
    return head


def _last(path: str) -> str:
    return path.rpartition(".")[2]


def _children_table() -> dict[str, dict[str, tuple[str, Leaf | Section | Items]]]:
    table: dict[str, dict[str, tuple[str, Leaf | Section | Items]]] = {"": {}}
    for path, entry in SCHEMA.items():
        if isinstance(entry, Section):
            table[path] = {}
        elif isinstance(entry, Items):
            table[path + "[]"] = {}
        table[_parent(path)][_last(path)] = (path, entry)
    return table


_CHILDREN = _children_table()


def _section_class(schema_path: str) -> type:
    if schema_path == "":
        return ProblemSpec
    entry = SCHEMA[schema_path.removesuffix("[]")]
    assert isinstance(entry, (Section, Items))
    return entry.cls


def _field_default(cls: type, name: str) -> Any:
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
    return dataclasses.MISSING


# --------------------------------------------------------------------------- cross-key checks


def _check_inputs(values: dict[str, Any], entries: dict[str, _Node], path: str, ctx: _Ctx) -> bool:
    lo, hi = values.get("min"), values.get("max")
    if lo is None or hi is None:
        return True
    ok = True
    blame = entries.get("min") or entries.get("max")
    for k, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if a >= b and blame is not None:
            ctx.add(
                blame, f"{path}.min[{k}]", f"must be < {path}.max[{k}] ({_fmt(b)}), got {_fmt(a)}"
            )
            ok = False
    return ok


def _number(node: _Node | None) -> float | None:
    """The value of a numeric scalar node, else None (no issue recorded)."""
    if node is not None and node.kind == "scalar" and node.tag in ("int", "float"):
        return float(node.value)
    return None


def _check_scenario(
    values: dict[str, Any], entries: dict[str, _Node], path: str, ctx: _Ctx
) -> bool:
    """Cross-key checks; they read the nodes, so they run even if some entries are invalid."""
    ok = True
    obs = entries.get("obstacles")
    n_obs = len(obs.value) if obs is not None and obs.kind == "seq" else 0
    if obs is not None and ctx.capacity is not None and n_obs > ctx.capacity:
        ctx.add(
            obs, f"{path}.obstacles", f"{n_obs} obstacles but obstacles.capacity is {ctx.capacity}"
        )
        ok = False
    refs = entries.get("references")
    if refs is not None and refs.kind == "seq":
        prev: float | None = None
        for i, el in enumerate(refs.value):
            at_node = el.value.get("at") if el.kind == "map" else None
            at = _number(at_node)
            if at is None or at_node is None:
                continue
            if i == 0 and at != 0:
                ctx.add(
                    at_node,
                    f"{path}.references[0].at",
                    f"the first reference change must be at 0, got {_fmt(at)}",
                )
                ok = False
            if prev is not None and at <= prev:
                ctx.add(
                    at_node,
                    f"{path}.references[{i}].at",
                    f"must be later than the previous change (at {_fmt(prev)}), got {_fmt(at)}",
                )
                ok = False
            prev = at
    start = values.get("start")
    if start:
        seen: dict[tuple[float, ...], int] = {}
        for i, p in enumerate(start):
            if p in seen:
                ctx.add(
                    entries["start"],
                    f"{path}.start",
                    f"agents {seen[p]} and {i} start at the same position {list(p)}",
                )
                ok = False
            seen.setdefault(p, i)
    if _names_generator(entries):
        ok = _generate(values, entries, path, ctx) and ok
    return ok


_GENERATED = ("duration", "start", "references", "obstacles")  # what a scenario family fills


def _names_generator(entries: dict[str, _Node]) -> bool:
    """Whether a scenario mapping's ``generator.family`` is given and not null."""
    gen = entries.get("generator")
    fam = gen.value.get("family") if gen is not None and gen.kind == "map" else None
    return fam is not None and not _is_null(fam)


def _node_at(node: _Node, keys: Sequence[str]) -> _Node:
    """The deepest node along ``keys`` below ``node`` (to blame a generator knob's line)."""
    for key in keys:
        if node.kind != "map" or key not in node.value:
            break
        node = node.value[key]
    return node


def _generate(values: dict[str, Any], entries: dict[str, _Node], path: str, ctx: _Ctx) -> bool:
    """Fill the generated keys of a scenario from its family; given ones must match them."""
    gen = values.get("generator")
    needed = (ctx.agents, ctx.separation, ctx.obstacles)
    if not isinstance(gen, GeneratorSpec) or gen.family is None or None in needed:
        return False  # the reason has been reported where the value is
    try:
        lay = _families.layout(gen, *needed)  # type: ignore[arg-type]
    except _families.ScenarioError as e:
        keys = e.key.split(".")
        ctx.add(_node_at(entries["generator"], keys[1:]), f"{path}.{e.key}", e.message)
        return False
    made = {
        "duration": lay.duration,
        "start": lay.start,
        "references": (ReferenceChange(0.0, lay.targets),),
        "obstacles": lay.cylinders,
    }
    ok = True
    for key, value in made.items():
        if key not in entries:
            values[key] = value
        elif key in values and values[key] != value:
            ctx.add(
                entries[key],
                f"{path}.{key}",
                f"is generated by scenario.generator "
                f"({gen.name}); leave it out, or set scenario.generator.family: null to "
                "give it explicitly",
            )
            ok = False
    if values.get("description") is None:
        values["description"] = lay.description
    return ok


def _check_family(values: dict[str, Any], entries: dict[str, _Node], path: str, ctx: _Ctx) -> bool:
    """A family's knobs alone: every [min, max] range ordered."""
    issues = _families.knob_issues(_last(path), values)
    for key, message in issues:
        ctx.add(entries[key], f"{path}.{key}", message)
    return not issues


def _check_wind(values: dict[str, Any], entries: dict[str, _Node], path: str, ctx: _Ctx) -> bool:
    lo, hi = values.get("min"), values.get("max")
    if lo is None or hi is None:
        return True
    ok = True
    blame = entries.get("max") or entries.get("min")
    for k, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if b < a and blame is not None:
            ctx.add(
                blame, f"{path}.max[{k}]", f"must be >= {path}.min[{k}] ({_fmt(a)}), got {_fmt(b)}"
            )
            ok = False
    return ok


def _check_separation(
    values: dict[str, Any], entries: dict[str, _Node], path: str, ctx: _Ctx
) -> bool:
    """Soft margins and adaptive margins are two designs of the same margins: one at most."""
    if values.get("soft_weight") is None or values.get("recovery") is None:
        return True
    ctx.add(
        entries["recovery"],
        f"{path}.recovery",
        f"adaptive margins cannot be combined with soft margins ({path}.soft_weight);"
        " set one of them to null",
    )
    return False


_CHECKS: dict[str, Callable[[dict[str, Any], dict[str, _Node], str, _Ctx], bool]] = {
    "inputs": _check_inputs,
    "separation": _check_separation,
    "scenario.plant.wind": _check_wind,
    "scenario": _check_scenario,
    "scenario.generator.random": _check_family,
    "scenario.generator.swap": _check_family,
}
_CONTEXT_KEYS = {
    "agents": "agents",
    "obstacles.capacity": "capacity",
    "separation": "separation",
    "obstacles": "obstacles",
}


# --------------------------------------------------------------------------- building


def _build(schema_path: str, path: str, node: _Node | None, where: _Node | tuple, ctx: _Ctx) -> Any:
    """Validate a mapping node against the schema section ``schema_path``."""
    cls = _section_class(schema_path)
    if node is not None and node.kind == "bad":
        return _BAD
    if node is None or _is_null(node):
        entries: dict[str, _Node] = {}
    elif node.kind != "map":
        ctx.add(node, path or "", f"expected a mapping of keys, got {_describe(node)}")
        return _BAD
    else:
        entries = node.value
    children = _CHILDREN[schema_path]
    generated = schema_path == "scenario" and _names_generator(entries)
    for key, node in entries.items():
        if key not in children:
            elsewhere = [p for p in SCHEMA if _last(p) == key]
            ctx.add(node, _join(path, key), _unknown_key(key, list(children), elsewhere))
    values: dict[str, Any] = {}
    ok = True
    for name, (full, entry) in children.items():
        cpath = _join(path, name)
        child = entries.get(name)
        if child is None:
            default = _field_default(cls, name)
            if generated and name in _GENERATED:
                pass  # filled by the scenario family (_generate)
            elif default is dataclasses.MISSING:
                ctx.add(where, cpath, "required key is missing")
                ok = False
            else:
                values[name] = default
        else:
            if isinstance(entry, Leaf):
                v = entry.type.parse(child, cpath, ctx)
            elif isinstance(entry, Section):
                if _is_null(child) and _field_default(cls, name) is None:
                    v = None
                else:
                    v = _build(full, cpath, child, child, ctx)
            else:
                v = _build_items(full, cpath, entry, child, ctx)
            if v is _BAD:
                ok = False
            else:
                values[name] = v
        for ckey, attr in _CONTEXT_KEYS.items():  # values later sections depend on
            if ckey == full:
                setattr(ctx, attr, values.get(name))
            elif _parent(ckey) == full:
                setattr(ctx, attr, getattr(values.get(name), _last(ckey), None))
    check = _CHECKS.get(schema_path)
    if check is not None:
        ok = check(values, entries, path, ctx) and ok
    return cls(**values) if ok else _BAD


def _build_items(full: str, path: str, entry: Items, node: _Node, ctx: _Ctx) -> Any:
    if node.kind == "bad":
        return _BAD
    elements = [] if _is_null(node) else node.value
    if node.kind != "seq" and not _is_null(node):
        ctx.add(node, path, f"expected a list, got {_describe(node)}")
        return _BAD
    if len(elements) < entry.min_items:
        what = "entry" if entry.min_items == 1 else "entries"
        ctx.add(node, path, f"expected at least {entry.min_items} {what}, got {len(elements)}")
        return _BAD
    items = [_build(full + "[]", f"{path}[{i}]", el, el, ctx) for i, el in enumerate(elements)]
    return _BAD if any(v is _BAD for v in items) else tuple(items)


def _build_problem(root: Any, source: str, ctx: _Ctx) -> Any:
    where = (f"{source}:1", (0, 1))
    if root is _BAD:
        return _BAD
    if root is not None and root.kind != "map":
        ctx.add(where, "", f"expected a mapping of keys at the top level, got {_describe(root)}")
        return _BAD
    return _build("", "", root, where, ctx)


# --------------------------------------------------------------------------- overrides

_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def _override_target(
    text: str, where: tuple[str, tuple[int, int]], ctx: _Ctx
) -> tuple[list[str | int], str] | None:
    """Parse the KEY of KEY=VALUE into segments; check it names a schema key."""
    key = text.strip()
    segments: list[str | int] = []
    schema_parts: list[str] = []
    for part in key.split("."):
        m = _SEGMENT.fullmatch(part.strip())
        if not m:
            ctx.add(
                where,
                key,
                "not a key path (use dotted names such as "
                "solver.max_outer_iterations, [i] for list entries)",
            )
            return None
        segments.append(m[1])
        schema_parts.append(m[1])
        for idx in re.findall(r"\[(\d+)\]", m[2]):
            segments.append(int(idx))
            schema_parts[-1] += "[]"
    spath = ".".join(schema_parts)
    if spath in SCHEMA:
        return segments, key
    base = SCHEMA.get(spath.removesuffix("[]")) if spath.endswith("[]") else None
    if isinstance(base, Items) or (
        isinstance(base, Leaf) and isinstance(base.type, (Vec, PositionsType))
    ):
        return segments, key  # one entry of a list, e.g. weights.Qx[2]
    close = difflib.get_close_matches(spath, list(SCHEMA), n=1, cutoff=0.6)
    same_leaf = [p for p in SCHEMA if _last(p) == _last(spath)]
    if close:
        msg = f"unknown key; did you mean '{close[0]}'?"
    elif same_leaf:
        msg = f"unknown key; did you mean '{same_leaf[0]}'?"
    else:
        msg = "unknown key (the keys are listed in docs/problem-file.md)"
    ctx.add(where, key, msg)
    return None


def _apply_overrides(
    root: Any, overrides: Sequence[str], ctx: _Ctx, only_prefix: str | None = None
) -> Any:
    """Splice each ``KEY=VALUE`` (VALUE parsed as YAML) into the located tree, in order."""
    for rank, text in enumerate(overrides, start=10):
        loc = f"--set {text}"
        where = (loc, (rank, 0))
        key, sep, value = text.partition("=")
        if not sep:
            ctx.add(where, "", "expected KEY=VALUE, e.g. --set agents=9")
            continue
        target = _override_target(key, where, ctx)
        if target is None:
            continue
        segments, key = target
        if only_prefix is not None and segments[0] != only_prefix:
            ctx.add(where, key, f"only {only_prefix}.* keys can be set here")
            continue
        node = _compose(value, loc, rank, ctx, path=key, fixed_loc=loc)
        if node is _BAD:
            continue
        if node is None:
            node = _Node("scalar", None, loc, (rank, 0), "null", "")
        node.loc, node.order = where
        if root is None:
            root = _Node("map", {}, loc, (rank, 0))
        if root is _BAD:
            continue
        _splice(root, segments, node, key, where, ctx)
    return root


def _splice(
    root: _Node,
    segments: list[str | int],
    value: _Node,
    key: str,
    where: tuple[str, tuple[int, int]],
    ctx: _Ctx,
) -> None:
    created: list[tuple[_Node, str]] = []  # sections created on the way, undone on error

    def fail(message: str) -> None:
        for parent, name in reversed(created):
            del parent.value[name]
        ctx.add(where, key, message)

    cur, done = root, ""
    for i, seg in enumerate(segments):
        last = i == len(segments) - 1
        if isinstance(seg, str):
            if cur.kind != "map":
                return fail(f"cannot set it: '{done}' is not a mapping (see {cur.loc})")
            if last:
                cur.value[seg] = value
                return None
            nxt = cur.value.get(seg)
            if nxt is None or _is_null(nxt):
                if isinstance(segments[i + 1], int):
                    return fail(f"'{_join(done, seg)}' has no entries to index")
                nxt = _Node("map", {}, *where)
                created.append((cur, seg))
                cur.value[seg] = nxt
            cur, done = nxt, _join(done, seg)
        else:
            if cur.kind != "seq" or seg >= len(cur.value):
                n = len(cur.value) if cur.kind == "seq" else 0
                return fail(f"'{done}' has no entry [{seg}] ({n} entries)")
            if last:
                cur.value[seg] = value
                return None
            cur, done = cur.value[seg], f"{done}[{seg}]"
    return None


# --------------------------------------------------------------------------- public API


def _read(path: str | Path, ctx: _Ctx) -> str | None:
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        ctx.add((str(path), (0, 0)), "", f"cannot read the file: {getattr(e, 'strerror', e)}")
        return None


def _load(
    text: str | None,
    filename: str,
    overrides: Sequence[str],
    scenario: tuple[str | None, str] | None,
    ctx: _Ctx,
) -> ProblemSpec:
    root = _BAD if text is None else _compose(text, filename, 0, ctx)
    if scenario is not None:
        stext, sname = scenario
        snode = _BAD if stext is None else _compose(stext, sname, 1, ctx, path="scenario")
        snode = _unwrap_scenario(snode)
        if isinstance(root, _Node) and root.kind == "map" and snode is not _BAD:
            if snode is None:
                ctx.add((f"{sname}:1", (1, 1)), "scenario", "the scenario file is empty")
            else:
                snode.loc, snode.order = f"{sname}:1", (1, 1)
                root.value["scenario"] = snode
        elif root is None and isinstance(snode, _Node):
            root = _Node("map", {"scenario": snode}, f"{filename}:1", (0, 1))
    root = _apply_overrides(root, overrides, ctx)
    spec = _build_problem(root, filename, ctx)
    ctx.raise_if_any()
    return spec


def _unwrap_scenario(node: Any) -> Any:
    """Accept a scenario file written as ``scenario: {...}`` as well as the bare mapping."""
    if isinstance(node, _Node) and node.kind == "map" and list(node.value) == ["scenario"]:
        return node.value["scenario"]
    return node


def load_problem_text(
    text: str, filename: str = "<string>", overrides: Sequence[str] = ()
) -> ProblemSpec:
    """Validate problem-file text; ``filename`` is used in the issue locations."""
    return _load(text, filename, overrides, None, _Ctx())


def load_problem(
    path: str | Path, overrides: Sequence[str] = (), scenario: str | Path | None = None
) -> ProblemSpec:
    """Load and validate a problem file, then apply ``--set`` overrides.

    ``scenario``: a scenario file (``--scenario``) replacing the file's ``scenario`` section
    before the overrides are applied (so ``--set scenario.seed=3`` still works).
    """
    ctx = _Ctx()
    text = _read(path, ctx)
    scen = None if scenario is None else (_read(scenario, ctx), str(scenario))
    return _load(text, str(path), overrides, scen, ctx)


def _problem_ctx(problem: ProblemSpec) -> _Ctx:
    """Issue collector knowing what a scenario is checked and generated against."""
    return _Ctx(
        agents=problem.agents,
        capacity=problem.obstacles.capacity,
        separation=problem.separation,
        obstacles=problem.obstacles,
    )


def load_scenario_text(
    text: str, filename: str, problem: ProblemSpec, overrides: Sequence[str] = ()
) -> ScenarioSpec:
    """Validate a scenario mapping against ``problem`` (its agents and obstacle capacity)."""
    ctx = _problem_ctx(problem)
    snode = _unwrap_scenario(_compose(text, filename, 0, ctx, path="scenario"))
    if snode is None:
        ctx.add((f"{filename}:1", (0, 1)), "scenario", "the scenario file is empty")
    return _scenario_of(snode, f"{filename}:1", overrides, ctx)


def scenario_from_dict(
    data: dict[str, Any],
    problem: ProblemSpec,
    source: str = "<dict>",
    overrides: Sequence[str] = (),
) -> ScenarioSpec:
    """Validate a scenario mapping given as plain data (``source`` names it in issues);
    a ``generator.family`` in it is generated for ``problem``."""
    ctx = _problem_ctx(problem)
    return _scenario_of(_from_python(data, source, (0, 0)), source, overrides, ctx)


def _scenario_of(snode: Any, loc: str, overrides: Sequence[str], ctx: _Ctx) -> Any:
    """Build a located scenario mapping (``loc`` blames the mapping itself)."""
    if isinstance(snode, _Node):
        snode.loc, snode.order = loc, (0, 1)
    root = _Node("map", {"scenario": snode}, loc, (0, 1)) if isinstance(snode, _Node) else _BAD
    root = _apply_overrides(root, overrides, ctx, only_prefix="scenario")
    scen = _BAD
    if isinstance(root, _Node):
        node = root.value.get("scenario")
        scen = _build("scenario", "scenario", node, (loc, (0, 1)), ctx)
    ctx.raise_if_any()
    return scen


def load_scenario(
    path: str | Path, problem: ProblemSpec, overrides: Sequence[str] = ()
) -> ScenarioSpec:
    """Load a scenario file (just the scenario mapping) for ``--scenario FILE``."""
    ctx = _Ctx()
    text = _read(path, ctx)
    ctx.raise_if_any()
    return load_scenario_text(text or "", str(path), problem, overrides)


def spec_from_dict(
    data: dict[str, Any], source: str = "<dict>", overrides: Sequence[str] = ()
) -> ProblemSpec:
    """Validate plain data (e.g. a manifest's ``ProblemSpec.to_dict()``) like a file."""
    ctx = _Ctx()
    root = _apply_overrides(_from_python(data, source, (0, 0)), overrides, ctx)
    spec = _build_problem(root, source, ctx)
    ctx.raise_if_any()
    return spec


def validate_spec(spec: ProblemSpec) -> ProblemSpec:
    """Re-validate a programmatically built or ``replace``d spec (raises ProblemFileError)."""
    return spec_from_dict(spec.to_dict(), "<spec>")


def apply_overrides(spec: ProblemSpec, overrides: Sequence[str]) -> ProblemSpec:
    """Apply ``KEY=VALUE`` overrides to a validated spec and re-validate.

    Scenario positions are stored resolved, so ``agents=...`` needs new positions too; to
    sweep the agent count, load the file again with the override instead.
    """
    return spec_from_dict(spec.to_dict(), "<spec>", overrides)


# --------------------------------------------------------------------------- docs


def _yaml_text(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        if v.is_integer() and abs(v) < 1e15:
            return str(int(v))
        if 0 < abs(v) < 1e-3:
            mantissa, exponent = f"{v:e}".split("e")
            return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
        return repr(v)
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_yaml_text(x) for x in v) + "]"
    return str(v)


def _doc_default(path: str) -> str:
    cls = _section_class(_parent(path))
    d = _field_default(cls, _last(path))
    if d is dataclasses.MISSING:
        return "required"
    if dataclasses.is_dataclass(d):
        return ""
    return f"`{_yaml_text(d)}`"


def schema_markdown() -> str:
    """The key reference table (key, type, default, meaning), rendered from SCHEMA."""
    rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for path, entry in SCHEMA.items():
        if isinstance(entry, Section):
            typ = "mapping"
        elif isinstance(entry, Items):
            typ = "list of mappings" + (f" (at least {entry.min_items})" if entry.min_items else "")
        else:
            typ = entry.type.name
        cells = [f"`{path}`", typ, _doc_default(path), entry.doc]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows) + "\n"


DOCS_BEGIN = (
    "<!-- BEGIN KEY TABLE: generated from codegen/spec/loader.py SCHEMA by "
    "`cnmpc-gen keys --write-docs docs/problem-file.md`; "
    "do not edit by hand -->"
)
DOCS_END = "<!-- END KEY TABLE -->"


def update_docs(text: str) -> str:
    """``text`` with the block between the key-table markers replaced by schema_markdown()."""
    start, end = text.index(DOCS_BEGIN), text.index(DOCS_END)
    return text[:start] + DOCS_BEGIN + "\n\n" + schema_markdown() + "\n" + text[end:]
