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

    @staticmethod
    def _expect(node: Node, path: str, ctx: Ctx, fits: bool, expected: str) -> bool:
        """Whether ``node`` is of the kind the type reads (``fits``); if not, reports
        ``expected <expected>, got ...`` (a bad node was reported when it was read)."""
        if node.kind == "bad":
            return False
        if not fits:
            ctx.add(node, path, f"expected {expected}, got {describe(node)}")
        return fits


def _is_scalar(node: Node, *tags: str) -> bool:
    return node.kind == "scalar" and node.tag in tags


def _bounds_text(gt: Any, ge: Any, lt: Any, le: Any) -> str:
    parts = [
        f"{op} {fmt(v)}"
        for op, v in ((">", gt), (">=", ge), ("<", lt), ("<=", le))
        if v is not None
    ]
    return ", ".join(parts)


def _in_bounds(
    v: float, bounds: tuple[Any, Any, Any, Any], node: Node, path: str, ctx: Ctx
) -> bool:
    """Whether ``v`` keeps the bounds (gt, ge, lt, le); if not, reports the first it breaks."""
    gt, ge, lt, le = bounds
    for op, bound, ok in (
        (">", gt, lambda: v > gt),
        (">=", ge, lambda: v >= ge),
        ("<", lt, lambda: v < lt),
        ("<=", le, lambda: v <= le),
    ):
        if bound is not None and not ok():
            ctx.add(node, path, f"must be {op} {fmt(bound)}, got {fmt(v)}")
            return False
    return True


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
        if not self._expect(node, path, ctx, _is_scalar(node, "int", "float"), "a number"):
            return BAD
        v = float(node.value)
        if not math.isfinite(v):
            ctx.add(node, path, f"must be finite, got {node.raw}")
            return BAD
        return v if _in_bounds(v, self.bounds, node, path, ctx) else BAD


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
        if not self._expect(node, path, ctx, _is_scalar(node, "int"), "an integer"):
            return BAD
        return int(node.value) if _in_bounds(node.value, self.bounds, node, path, ctx) else BAD


class Str(ValueType):
    """A string, optionally matching a regular expression."""

    def __init__(self, pattern: str | None = None):
        self.pattern = pattern
        self.name = f"string matching `{pattern}`" if pattern else "non-empty string"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if not self._expect(node, path, ctx, _is_scalar(node, "str"), "a string"):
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
        expected = f"one of {', '.join(self.choices)}"
        if not self._expect(node, path, ctx, _is_scalar(node, "str"), expected):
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
        literal = node.kind == "scalar" and node.tag != "null"
        if not self._expect(node, path, ctx, literal, "an IP address"):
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
        if not self._expect(node, path, ctx, _is_scalar(node, "bool"), "true or false"):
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
        if not self._expect(node, path, ctx, node.kind == "seq", f"a list of {self.n} values"):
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


class Seq(ValueType):
    """A list of any length (at least ``min_items``) of values of one type."""

    def __init__(self, item: ValueType, min_items: int = 0):
        self.item, self.min_items = item, min_items
        self.name = f"list of {item.name}"

    def parse(self, node: Node, path: str, ctx: Ctx) -> Any:
        if not self._expect(node, path, ctx, node.kind == "seq", "a list"):
            return BAD
        if len(node.value) < self.min_items:
            ctx.add(node, path, f"expected at least {self.min_items} items, got {len(node.value)}")
            return BAD
        items = [self.item.parse(el, f"{path}[{i}]", ctx) for i, el in enumerate(node.value)]
        return BAD if any(v is BAD for v in items) else tuple(items)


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
        expected = "a list of [x, y, z] positions or a {line: ...} / {grid: ...} generator"
        if not self._expect(node, path, ctx, node.kind in ("seq", "map"), expected):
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
