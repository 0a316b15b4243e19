"""Located YAML nodes: problem-file text read into a tree that keeps each value's file:line.

Plain scalars resolve by the YAML 1.2 core schema. :class:`Ctx` collects the issues found
while reading and validating, sorted into reading order when raised.
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from codegen.errors import Issue, ProblemFileError
from codegen.spec.models import ObstaclesSpec, SeparationSpec


@dataclass
class Node:
    """A YAML value with the location to blame for it (the line of its key)."""

    kind: str  # "map" (value: dict[str, Node]), "seq" (list[Node]), "scalar", "bad"
    value: Any
    loc: str
    order: tuple[int, int]  # (source rank, line): sorts issues in reading order
    tag: str = ""  # scalars: "int", "float", "str", "bool", "null", ...
    raw: str = ""  # scalars: the source text
    quoted: bool = False


BAD = object()  # parse result of an invalid value (its issue has been recorded)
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


@dataclass
class Ctx:
    """Issue collector plus the values other sections depend on."""

    agents: int | None = None
    capacity: int | None = None
    separation: SeparationSpec | None = None  # scenario families need these two
    obstacles: ObstaclesSpec | None = None
    _issues: list[tuple[tuple[int, int], int, Issue]] = field(
        default_factory=list, init=False, repr=False
    )

    def add(self, where: Node | tuple[str, tuple[int, int]], path: str, message: str) -> None:
        loc, order = (where.loc, where.order) if isinstance(where, Node) else where
        self._issues.append((order, len(self._issues), Issue(loc, path, message)))

    def raise_if_any(self) -> None:
        if self._issues:
            raise ProblemFileError([i for _, _, i in sorted(self._issues, key=lambda t: t[:2])])


def join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def compose(
    text: str, source: str, rank: int, ctx: Ctx, path: str = "", fixed_loc: str | None = None
) -> Any:
    """Parse YAML text into a located tree (None for an empty document, BAD on error)."""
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
        return BAD
    except yaml.YAMLError as e:
        ctx.add((fixed_loc or f"{source}:1", (rank, 1)), path, f"YAML error: {e}")
        return BAD
    if root is None:
        return None
    constructor = _Yaml12Constructor()

    def where(mark: Any) -> tuple[str, tuple[int, int]]:
        line = mark.line + 1
        return fixed_loc or f"{source}:{line}", (rank, line)

    def conv(node: Any, path: str, stack: frozenset[int]) -> Node:
        loc, order = where(node.start_mark)
        if id(node) in stack:
            ctx.add((loc, order), path, "recursive YAML alias")
            return Node("bad", None, loc, order)
        inner = stack | {id(node)}
        if isinstance(node, yaml.ScalarNode):
            try:
                value = constructor.construct_object(node, deep=True)
            except yaml.YAMLError as e:
                ctx.add((loc, order), path, f"cannot read value: {getattr(e, 'problem', e)}")
                return Node("bad", None, loc, order)
            tag = node.tag[len(_YAML_TAG) :] if node.tag.startswith(_YAML_TAG) else node.tag
            return Node("scalar", value, loc, order, tag, str(node.value), node.style in ("'", '"'))
        if node.tag not in (_YAML_TAG + "map", _YAML_TAG + "seq"):
            ctx.add((loc, order), path, f"unsupported YAML tag {node.tag}")
            return Node("bad", None, loc, order)
        if isinstance(node, yaml.SequenceNode):
            items = [conv(v, f"{path}[{i}]", inner) for i, v in enumerate(node.value)]
            return Node("seq", items, loc, order)
        try:
            constructor.flatten_mapping(node)  # resolve YAML merge keys (<<)
        except yaml.YAMLError as e:
            ctx.add((loc, order), path, f"cannot merge: {getattr(e, 'problem', e)}")
            return Node("bad", None, loc, order)
        out: dict[str, Node] = {}
        for knode, vnode in node.value:
            kloc, korder = where(knode.start_mark)
            if not isinstance(knode, yaml.ScalarNode):
                ctx.add((kloc, korder), path, "keys must be plain names")
                continue
            key = str(knode.value)
            if key in out:
                ctx.add((kloc, korder), join(path, key), f"duplicate key '{key}'")
                continue
            child = conv(vnode, join(path, key), inner)
            child.loc, child.order = kloc, korder  # blame the key's line
            out[key] = child
        return Node("map", out, loc, order)

    return conv(root, path, frozenset())


def from_python(obj: Any, loc: str, order: tuple[int, int]) -> Node:
    """Located tree of plain Python data (e.g. ``ProblemSpec.to_dict()``)."""
    if isinstance(obj, dict):
        return Node("map", {str(k): from_python(v, loc, order) for k, v in obj.items()}, loc, order)
    if isinstance(obj, (list, tuple)):
        return Node("seq", [from_python(v, loc, order) for v in obj], loc, order)
    tag = {bool: "bool", int: "int", float: "float", str: "str", type(None): "null"}.get(
        type(obj), type(obj).__name__
    )
    raw = "null" if obj is None else str(obj).lower() if isinstance(obj, bool) else str(obj)
    return Node("scalar", obj, loc, order, tag, raw, isinstance(obj, str))


def is_null(node: Node | None) -> bool:
    return node is not None and node.kind == "scalar" and node.tag == "null"


def describe(node: Node) -> str:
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


def fmt(v: float | int) -> str:
    return repr(v)


def unknown_key(key: str, valid: Sequence[str], elsewhere: Sequence[str] = ()) -> str:
    for name in valid:
        if name.lower() == key.lower():
            return f"unknown key '{key}'; did you mean '{name}'?"
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.6)
    if close:
        return f"unknown key '{key}'; did you mean '{close[0]}'?"
    if elsewhere:
        return f"unknown key '{key}' here; did you mean '{elsewhere[0]}'?"
    return f"unknown key '{key}' (valid keys: {', '.join(valid)})"
