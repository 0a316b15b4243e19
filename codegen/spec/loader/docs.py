"""The docs table: the key reference in docs/problem-file.md, rendered from the key table."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from codegen.spec.loader.keys import (
    SCHEMA,
    Items,
    Section,
    field_default,
    last,
    parent,
    section_class,
)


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
    cls = section_class(parent(path))
    d = field_default(cls, last(path))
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
    "<!-- BEGIN KEY TABLE: generated from codegen/spec/loader/keys.py SCHEMA by "
    "`cnmpc-gen keys --write-docs docs/problem-file.md`; "
    "do not edit by hand -->"
)
DOCS_END = "<!-- END KEY TABLE -->"


def update_docs(text: str) -> str:
    """``text`` with the block between the key-table markers replaced by schema_markdown()."""
    start, end = text.index(DOCS_BEGIN), text.index(DOCS_END)
    return text[:start] + DOCS_BEGIN + "\n\n" + schema_markdown() + "\n" + text[end:]


def rewrite_docs(path: str | Path) -> Path:
    """Rewrite the key table between the markers of the Markdown file ``path`` in place
    (:func:`update_docs`); its path. OSError when it cannot be read or written, ValueError
    when it has no markers."""
    p = Path(path)
    p.write_text(update_docs(p.read_text(encoding="utf-8")), encoding="utf-8")
    return p
