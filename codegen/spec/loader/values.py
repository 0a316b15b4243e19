"""Value types of the key table: each checks a located node and converts its value."""

from __future__ import annotations

import abc
import difflib
import ipaddress
import math
import re
from typing import Any

from codegen.spec.loader.nodes import BAD, Ctx, Node, describe, fmt, is_null, join, unknown_key
from codegen.spec.models import grid_positions, line_positions


class ValueType(abc.ABC):
    """A leaf value type: ``name`` documents it, ``parse`` validates and converts a node."""

    name = "value"

    @abc.abstractmethod
    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        """The converted value, or BAD after reporting the issue in ctx."""


def _bounds_text(gt: Any, ge: Any, lt: Any, le: Any) -> str:
    parts = [
        f"{op} {fmt(v)}"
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
            return f"must be {op} {fmt(bound)}, got {fmt(v)}"
    return None


class Float(ValueType):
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

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        v: float | None = None
        if node.kind == "scalar" and node.tag in ("int", "float"):
            v = float(node.value)
        if v is None:
            ctx.add(node, path, f"expected a number, got {describe(node)}")
            return BAD
        if not math.isfinite(v):
            ctx.add(node, path, f"must be finite, got {node.raw}")
            return BAD
        err = _check_bounds(v, *self.bounds)
        if err:
            ctx.add(node, path, err)
            return BAD
        return v


class Int(ValueType):
    """An integer (a boolean or a float such as 5.0 is rejected)."""

    def __init__(self, ge: int | None = None, le: int | None = None):
        self.bounds = (None, ge, None, le)
        if ge is not None and le is not None:
            self.name = f"int in {ge}..{le}"
        else:
            b = _bounds_text(*self.bounds)
            self.name = f"int {b}" if b else "int"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if not (node.kind == "scalar" and node.tag == "int"):
            ctx.add(node, path, f"expected an integer, got {describe(node)}")
            return BAD
        err = _check_bounds(node.value, *self.bounds)
        if err:
            ctx.add(node, path, err)
            return BAD
        return int(node.value)


class Str(ValueType):
    """A string, optionally matching a regular expression."""

    def __init__(self, pattern: str | None = None):
        self.pattern = pattern
        self.name = f"string matching `{pattern}`" if pattern else "non-empty string"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if not (node.kind == "scalar" and node.tag == "str"):
            ctx.add(node, path, f"expected a string, got {describe(node)}")
            return BAD
        s = node.value
        if self.pattern and not re.fullmatch(self.pattern, s):
            ctx.add(
                node,
                path,
                f"must match {self.pattern} (a letter, then letters, digits or _), got '{s}'",
            )
            return BAD
        if not s:
            ctx.add(node, path, "must not be empty")
            return BAD
        return s


class Choice(ValueType):
    """One of a fixed set of strings."""

    def __init__(self, *choices: str):
        self.choices = choices
        self.name = "one of " + ", ".join(f"`{c}`" for c in choices)

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if not (node.kind == "scalar" and node.tag == "str"):
            ctx.add(node, path, f"expected one of {', '.join(self.choices)}, got {describe(node)}")
            return BAD
        if node.value not in self.choices:
            close = difflib.get_close_matches(node.value, self.choices, n=1, cutoff=0.5)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            ctx.add(
                node,
                path,
                f"unknown value '{node.value}'{hint} (one of: {', '.join(self.choices)})",
            )
            return BAD
        return node.value


class IPAddress(ValueType):
    """An IPv4 or IPv6 literal, stored in canonical form."""

    name = "IPv4 or IPv6 address"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if node.kind != "scalar" or node.tag == "null":
            ctx.add(node, path, f"expected an IP address, got {describe(node)}")
            return BAD
        try:
            return str(ipaddress.ip_address(node.raw.strip()))
        except ValueError:
            ctx.add(
                node,
                path,
                f"not a valid IPv4 or IPv6 address: '{node.raw}' (use a literal"
                " such as 127.0.0.1, 0.0.0.0 or ::1, not a host name)",
            )
            return BAD


class Bool(ValueType):
    """true or false (not 0/1, not a string)."""

    name = "bool"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if not (node.kind == "scalar" and node.tag == "bool"):
            ctx.add(node, path, f"expected true or false, got {describe(node)}")
            return BAD
        return bool(node.value)


class Nullable(ValueType):
    """``null`` or a value of the inner type."""

    def __init__(self, inner: ValueType):
        self.inner = inner
        self.name = f"null or {inner.name}"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        return None if is_null(node) else self.inner.parse(node, path, ctx)


class Vec(ValueType):
    """A list of exactly ``n`` values of one type."""

    def __init__(self, n: int, item: ValueType, nonzero: bool = False):
        self.n, self.item, self.nonzero = n, item, nonzero
        base, _, bounds = item.name.partition(" ")
        self.name = f"{base}[{n}]" + (f", each {bounds}" if bounds else "")

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if node.kind != "seq":
            ctx.add(node, path, f"expected a list of {self.n} values, got {describe(node)}")
            return BAD
        ok = True
        if len(node.value) != self.n:
            ctx.add(node, path, f"expected {self.n} values, got {len(node.value)}")
            ok = False
        items = [self.item.parse(el, f"{path}[{i}]", ctx) for i, el in enumerate(node.value)]
        if not ok or any(v is BAD for v in items):
            return BAD
        if self.nonzero and not any(items):
            ctx.add(node, path, "must not be all zeros")
            return BAD
        return tuple(items)


POINT = Vec(3, Float())
_LINE_DEFAULTS = {"axis": (0.0, 1.0, 0.0), "spacing": 0.5}
_GRID_DEFAULTS: dict[str, Any] = {"spacing": 0.5, "columns": None}


class PositionsType(ValueType):
    """One [x, y, z] per agent: an explicit list, ``{line: {center, axis, spacing}}`` or
    ``{grid: {center, spacing, columns}}``."""

    name = "positions"
    _parts = {"center": POINT, "axis": Vec(3, Float(), nonzero=True), "spacing": Float(gt=0)}
    _grid_parts = {"center": POINT, "spacing": Float(gt=0), "columns": Nullable(Int(ge=1))}
    _generators = {"line": (_parts, _LINE_DEFAULTS), "grid": (_grid_parts, _GRID_DEFAULTS)}

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if node.kind == "bad":
            return BAD
        if node.kind == "seq":
            points = [POINT.parse(el, f"{path}[{i}]", ctx) for i, el in enumerate(node.value)]
            if ctx.agents is not None and len(points) != ctx.agents:
                ctx.add(
                    node,
                    path,
                    f"expected {ctx.agents} positions (one [x, y, z] per agent,"
                    f" agents = {ctx.agents}), got {len(points)}",
                )
                return BAD
            if ctx.agents is None or any(p is BAD for p in points):
                return BAD
            return tuple(points)
        if node.kind != "map":
            ctx.add(
                node,
                path,
                "expected a list of [x, y, z] positions or a {line: ...} / {grid: ...} "
                f"generator, got {describe(node)}",
            )
            return BAD
        ok = True
        for key, child in node.value.items():
            if key not in self._generators:
                ctx.add(child, join(path, key), unknown_key(key, list(self._generators)))
                ok = False
        kinds = [k for k in self._generators if k in node.value]
        if len(kinds) != 1:
            ctx.add(node, path, "a position generator needs exactly one of the keys 'line', 'grid'")
            return BAD
        kind = kinds[0]
        parts, defaults = self._generators[kind]
        gen = node.value[kind]
        lpath = join(path, kind)
        if gen.kind != "map":
            ctx.add(gen, lpath, f"expected a mapping with {', '.join(parts)}, got {describe(gen)}")
            return BAD
        for key, child in gen.value.items():
            if key not in parts:
                ctx.add(child, join(lpath, key), unknown_key(key, list(parts)))
                ok = False
        vals: dict[str, Any] = {}
        for key, typ in parts.items():
            if key in gen.value:
                vals[key] = typ.parse(gen.value[key], join(lpath, key), ctx)
            elif key in defaults:
                vals[key] = defaults[key]
            else:
                ctx.add(gen, join(lpath, key), "required key is missing")
                vals[key] = BAD
        if not ok or ctx.agents is None or any(v is BAD for v in vals.values()):
            return BAD
        if kind == "grid":
            return grid_positions(vals["center"], vals["spacing"], vals["columns"], ctx.agents)
        return line_positions(vals["center"], vals["axis"], vals["spacing"], ctx.agents)
