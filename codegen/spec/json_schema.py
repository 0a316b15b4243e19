"""JSON Schemas of problem files and scenario files, generated from the loader's one table.

Editors that follow the yaml-language-server convention validate and complete a YAML file
against the schema its first line names (``# yaml-language-server: $schema=problem.schema.json``).
Everything here is derived from :data:`codegen.spec.loader.SCHEMA` (keys, nesting, value types,
bounds, docs) and from the dataclass defaults, so a key added there appears here by itself;
``problems/*.schema.json`` are committed copies that tests/test_schema.py keeps current.

The schema speaks YAML 1.2 (what editors parse), as the loader does since it resolves plain
scalars by the YAML 1.2 core schema. What JSON Schema cannot say is left to the loader: the
cross-key checks (``inputs.min < inputs.max``, positions per agent, obstacles per slot, the
reference schedule's order, generated keys agreeing with their family), that ``30.0`` is not
an integer (one JSON number) and that a number is finite (JSON has no NaN).

Command line: ``cnmpc-gen schema`` prints it; ``python -m codegen.spec.json_schema DIR``
rewrites both committed files.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from codegen.spec import loader as L
from codegen.spec.loader import values as V
from codegen.spec.loader.checks import GENERATED
from codegen.spec.loader.keys import CHILDREN, field_default, last, section_class

__all__ = [
    "DRAFT",
    "PROBLEM_SCHEMA",
    "SCENARIO_SCHEMA",
    "problem_schema",
    "scenario_schema",
    "schema_text",
    "value_schema",
    "write_schemas",
]

DRAFT = "http://json-schema.org/draft-07/schema#"  # the draft editors support best
PROBLEM_SCHEMA = "problem.schema.json"  # file names, next to the YAML files that use them
SCENARIO_SCHEMA = "scenario.schema.json"
_NOTE = (
    "Generated from codegen/spec/loader/keys.py SCHEMA by `cnmpc-gen schema`; do not edit by "
    "hand. The loader also runs cross-key checks this schema cannot express."
)


# --------------------------------------------------------------------------- value types


def _bounds(gt: Any, ge: Any, lt: Any, le: Any) -> dict[str, Any]:
    named = {"exclusiveMinimum": gt, "minimum": ge, "exclusiveMaximum": lt, "maximum": le}
    return {k: v for k, v in named.items() if v is not None}


def value_schema(t: V.ValueType) -> dict[str, Any]:
    """The JSON Schema of one leaf value type of the loader."""
    if isinstance(t, V.Nullable):
        return {"anyOf": [{"type": "null"}, value_schema(t.inner)]}
    if isinstance(t, V.Float):
        return {"type": "number", **_bounds(*t.bounds)}
    if isinstance(t, V.Int):
        return {"type": "integer", **_bounds(*t.bounds)}
    if isinstance(t, V.Bool):
        return {"type": "boolean"}
    if isinstance(t, V.Choice):
        return {"type": "string", "enum": list(t.choices)}
    if isinstance(t, V.Str):
        out: dict[str, Any] = {"type": "string", "minLength": 1}
        if t.pattern:
            out["pattern"] = f"^(?:{t.pattern})$"
        return out
    if isinstance(t, V.IPAddress):
        return {"type": "string", "anyOf": [{"format": "ipv4"}, {"format": "ipv6"}]}
    if isinstance(t, V.Vec):
        out = {"type": "array", "items": value_schema(t.item), "minItems": t.n, "maxItems": t.n}
        if t.nonzero:
            out["not"] = {"items": {"const": 0}}  # not all zeros
        return out
    if isinstance(t, V.Seq):
        return {"type": "array", "items": value_schema(t.item), "minItems": t.min_items}
    if isinstance(t, V.PositionsType):
        descriptions = {
            "line": "Agents on a line through `center` along `axis`, `spacing` apart, in agent "
            "order.",
            "grid": "Agents in rows of `columns` (null: ceil(sqrt(agents))) centred on "
            "`center`, `spacing` apart: columns along +y, rows stacked along -x.",
        }
        gens = {}
        for kind, (gen_parts, defaults) in t._generators.items():
            props = {k: value_schema(v) for k, v in gen_parts.items()}
            for k, d in defaults.items():
                props[k]["default"] = _json_value(d)
            gens[kind] = {
                "type": "object",
                "properties": props,
                "additionalProperties": False,
                "required": [k for k in gen_parts if k not in defaults],
                "description": descriptions[kind],
            }
        line, grid = gens["line"], gens["grid"]
        return {
            "anyOf": [
                {
                    "type": "array",
                    "items": value_schema(V.POINT),
                    "description": "One [x, y, z] per agent (as many as `agents`).",
                },
                {
                    "type": "object",
                    "properties": {"line": line},
                    "required": ["line"],
                    "additionalProperties": False,
                },
                {
                    "type": "object",
                    "properties": {"grid": grid},
                    "required": ["grid"],
                    "additionalProperties": False,
                },
            ]
        }
    raise TypeError(
        f"no JSON Schema for the loader's value type {type(t).__name__}: "
        "add it to codegen/spec/json_schema.py value_schema()"
    )


def _json_value(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_json_value(x) for x in v]
    return v


# --------------------------------------------------------------------------- sections


def _required(schema_path: str) -> list[str]:
    cls = section_class(schema_path)
    return [
        name for name in CHILDREN[schema_path] if field_default(cls, name) is dataclasses.MISSING
    ]


def _entry_schema(path: str, entry: L.Leaf | L.Section | L.Items, parent: str) -> dict:
    """The schema of key ``path`` (schema path) in section ``parent``."""
    if isinstance(entry, L.Leaf):
        out = {"description": entry.doc, **value_schema(entry.type)}
    elif isinstance(entry, L.Section):
        # null is an empty section (all defaults), or no section when its default is None
        nullable = field_default(section_class(parent), last(path)) is None or not _required(path)
        out = _section(path, entry.doc, nullable)
    else:
        item = _section(path + "[]", entry.doc, nullable=not _required(path + "[]"))
        out = {
            "description": entry.doc,
            "type": "array" if entry.min_items else ["array", "null"],
            "items": item,
        }
        if entry.min_items:
            out["minItems"] = entry.min_items
    default = field_default(section_class(parent), last(path))
    if default is not dataclasses.MISSING and not dataclasses.is_dataclass(default):
        out["default"] = _json_value(default)
    return out


def _section(schema_path: str, doc: str, nullable: bool) -> dict[str, Any]:
    """A mapping: its keys (no others), the required ones; nullable as the loader reads it."""
    props = {
        name: _entry_schema(full, entry, schema_path)
        for name, (full, entry) in CHILDREN[schema_path].items()
    }
    out: dict[str, Any] = {"type": ["object", "null"] if nullable else "object"}
    if doc:
        out["description"] = doc
    out["properties"] = props
    out["additionalProperties"] = False
    required = _required(schema_path)
    generated = [k for k in required if k in GENERATED] if schema_path == "scenario" else []
    if [k for k in required if k not in generated]:
        out["required"] = [k for k in required if k not in generated]
    if generated:  # a scenario naming generator.family gets these from the family
        out["if"] = {
            "properties": {
                "generator": {
                    "type": "object",
                    "required": ["family"],
                    "properties": {"family": {"type": "string"}},
                }
            },
            "required": ["generator"],
        }
        out["else"] = {"required": generated}
    return out


# --------------------------------------------------------------------------- documents


def problem_schema() -> dict[str, Any]:
    """The JSON Schema of a problem file (problems/*.yaml)."""
    body = _section("", "", nullable=False)
    return {
        "$schema": DRAFT,
        "title": "cnmpc-gen problem file",
        "$comment": _NOTE,
        "description": "A cnmpc-gen problem (docs/problem-file.md).",
        **body,
    }


def scenario_schema() -> dict[str, Any]:
    """The JSON Schema of a scenario file (``--scenario FILE``: the bare scenario mapping, or
    one key ``scenario`` holding it)."""
    scen = _entry_schema("scenario", L.SCHEMA["scenario"], "")
    scen["type"] = "object"  # an empty scenario file is an error
    scen.pop("default", None)
    ref = {"$ref": "#/definitions/scenario"}
    return {
        "$schema": DRAFT,
        "title": "cnmpc-gen scenario file",
        "$comment": _NOTE,
        "description": "A closed-loop scenario for `--scenario FILE` "
        "(docs/problem-file.md#a-scenario-in-its-own-file---scenario-file).",
        "definitions": {"scenario": scen},
        "anyOf": [
            ref,
            {
                "type": "object",
                "properties": {"scenario": ref},
                "required": ["scenario"],
                "additionalProperties": False,
            },
        ],
    }


_KINDS = {
    "problem": (PROBLEM_SCHEMA, problem_schema),
    "scenario": (SCENARIO_SCHEMA, scenario_schema),
}


def schema_text(kind: str = "problem") -> str:
    """The schema of ``kind`` (``problem`` or ``scenario``) as the committed JSON text."""
    if kind not in _KINDS:
        raise ValueError(f"unknown schema kind {kind!r} (one of: {', '.join(_KINDS)})")
    return json.dumps(_KINDS[kind][1](), indent=2, ensure_ascii=False) + "\n"


def write_schemas(folder: str | Path) -> list[Path]:
    """Write problem.schema.json and scenario.schema.json into ``folder``; their paths."""
    out = []
    for kind, (name, _) in _KINDS.items():
        path = Path(folder) / name
        path.write_text(schema_text(kind), encoding="utf-8")
        out.append(path)
    return out


if __name__ == "__main__":  # python -m codegen.spec.json_schema problems/
    write_schemas(sys.argv[1] if len(sys.argv) > 1 else "problems")
