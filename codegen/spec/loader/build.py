"""Validation: a located tree walked against the key table into the spec dataclasses."""

from __future__ import annotations

import dataclasses
from typing import Any

from codegen.spec.loader.checks import CHECKS, GENERATED, names_generator
from codegen.spec.loader.keys import (
    CHILDREN,
    SCHEMA,
    Items,
    Leaf,
    Section,
    field_default,
    last,
    parent,
    section_class,
)
from codegen.spec.loader.nodes import BAD, Ctx, Node, describe, is_null, join, unknown_key

#: Values later sections are checked against: key path -> Ctx attribute.
_CONTEXT_KEYS = {
    "agents": "agents",
    "obstacles.capacity": "capacity",
    "separation": "separation",
    "obstacles": "obstacles",
}


def build_section(
    schema_path: str, path: str, node: Node | None, where: Node | tuple, ctx: Ctx
) -> Any:
    """Validate a mapping node against the schema section ``schema_path``."""
    cls = section_class(schema_path)
    if node is not None and node.kind == "bad":
        return BAD
    if node is None or is_null(node):
        entries: dict[str, Node] = {}
    elif node.kind != "map":
        ctx.add(node, path or "", f"expected a mapping of keys, got {describe(node)}")
        return BAD
    else:
        entries = node.value
    children = CHILDREN[schema_path]
    generated = schema_path == "scenario" and names_generator(entries)
    for key, node in entries.items():
        if key not in children:
            elsewhere = [p for p in SCHEMA if last(p) == key]
            ctx.add(node, join(path, key), unknown_key(key, list(children), elsewhere))
    values: dict[str, Any] = {}
    ok = True
    for name, (full, entry) in children.items():
        cpath = join(path, name)
        child = entries.get(name)
        if child is None:
            default = field_default(cls, name)
            if generated and name in GENERATED:
                pass  # filled by the scenario family (checks.py)
            elif default is dataclasses.MISSING:
                ctx.add(where, cpath, "required key is missing")
                ok = False
            else:
                values[name] = default
        else:
            if isinstance(entry, Leaf):
                v = entry.type.parse(child, cpath, ctx)
            elif isinstance(entry, Section):
                if is_null(child) and field_default(cls, name) is None:
                    v = None
                else:
                    v = build_section(full, cpath, child, child, ctx)
            else:
                v = _build_items(full, cpath, entry, child, ctx)
            if v is BAD:
                ok = False
            else:
                values[name] = v
        for ckey, attr in _CONTEXT_KEYS.items():  # values later sections depend on
            if ckey == full:
                setattr(ctx, attr, values.get(name))
            elif parent(ckey) == full:
                setattr(ctx, attr, getattr(values.get(name), last(ckey), None))
    check = CHECKS.get(schema_path)
    if check is not None:
        ok = check(values, entries, path, ctx) and ok
    return cls(**values) if ok else BAD


def _build_items(full: str, path: str, entry: Items, node: Node, ctx: Ctx) -> Any:
    if node.kind == "bad":
        return BAD
    elements = [] if is_null(node) else node.value
    if node.kind != "seq" and not is_null(node):
        ctx.add(node, path, f"expected a list, got {describe(node)}")
        return BAD
    if len(elements) < entry.min_items:
        what = "entry" if entry.min_items == 1 else "entries"
        ctx.add(node, path, f"expected at least {entry.min_items} {what}, got {len(elements)}")
        return BAD
    items = [
        build_section(full + "[]", f"{path}[{i}]", el, el, ctx) for i, el in enumerate(elements)
    ]
    return BAD if any(v is BAD for v in items) else tuple(items)


def build_problem(root: Any, source: str, ctx: Ctx) -> Any:
    where = (f"{source}:1", (0, 1))
    if root is BAD:
        return BAD
    if root is not None and root.kind != "map":
        ctx.add(where, "", f"expected a mapping of keys at the top level, got {describe(root)}")
        return BAD
    return build_section("", "", root, where, ctx)
