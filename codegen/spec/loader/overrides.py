"""Overrides: ``--set KEY=VALUE`` spliced into the located tree before validation."""

from __future__ import annotations

import difflib
import re
from collections.abc import Sequence
from typing import Any

from codegen.spec.loader.keys import SCHEMA, Items, Leaf, last
from codegen.spec.loader.nodes import BAD, Ctx, Node, compose, is_null, join
from codegen.spec.loader.values import PositionsType, Vec

_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def _override_target(
    text: str, where: tuple[str, tuple[int, int]], ctx: Ctx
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
    same_leaf = [p for p in SCHEMA if last(p) == last(spath)]
    if close:
        msg = f"unknown key; did you mean '{close[0]}'?"
    elif same_leaf:
        msg = f"unknown key; did you mean '{same_leaf[0]}'?"
    else:
        msg = "unknown key (the keys are listed in docs/problem-file.md)"
    ctx.add(where, key, msg)
    return None


def splice_overrides(
    root: Any, overrides: Sequence[str], ctx: Ctx, only_prefix: str | None = None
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
        node = compose(value, loc, rank, ctx, path=key, fixed_loc=loc)
        if node is BAD:
            continue
        if node is None:
            node = Node("scalar", None, loc, (rank, 0), "null", "")
        node.loc, node.order = where
        if root is None:
            root = Node("map", {}, loc, (rank, 0))
        if root is BAD:
            continue
        _splice(root, segments, node, key, where, ctx)
    return root


def _splice(
    root: Node,
    segments: list[str | int],
    value: Node,
    key: str,
    where: tuple[str, tuple[int, int]],
    ctx: Ctx,
) -> None:
    created: list[tuple[Node, str]] = []  # sections created on the way, undone on error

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
            if nxt is None or is_null(nxt):
                if isinstance(segments[i + 1], int):
                    return fail(f"'{join(done, seg)}' has no entries to index")
                nxt = Node("map", {}, *where)
                created.append((cur, seg))
                cur.value[seg] = nxt
            cur, done = nxt, join(done, seg)
        else:
            if cur.kind != "seq" or seg >= len(cur.value):
                n = len(cur.value) if cur.kind == "seq" else 0
                return fail(f"'{done}' has no entry [{seg}] ({n} entries)")
            if last:
                cur.value[seg] = value
                return None
            cur, done = cur.value[seg], f"{done}[{seg}]"
    return None
