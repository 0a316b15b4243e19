"""Problem files: YAML -> validated :class:`codegen.spec.models.ProblemSpec`.

One key table (:data:`SCHEMA`, key path -> entry) drives validation, ``--set`` overrides and
the key reference in ``docs/problem-file.md`` (:func:`schema_markdown`). Defaults are not
repeated there: they are read from the dataclasses in :mod:`codegen.spec.models`.

A scenario naming a family (``scenario.generator.family``) is generated during validation
(:mod:`codegen.spec.scenarios`), after the overrides, so a loaded spec is always concrete.

Every problem is reported, not only the first, as ``file:line: key.path: what is wrong`` (or
``--set key=value: key.path: ...`` for an override), collected in a :class:`ProblemFileError`.
``cnmpc-gen validate`` prints the resolved spec as JSON; ``cnmpc-gen keys --write-docs``
regenerates the key table.

The modules, one job each: :mod:`~codegen.spec.loader.nodes` (YAML read into located nodes),
:mod:`~codegen.spec.loader.values` (value types), :mod:`~codegen.spec.loader.keys` (the key
table), :mod:`~codegen.spec.loader.checks` (cross-field checks),
:mod:`~codegen.spec.loader.build` (validation of a located tree against the table),
:mod:`~codegen.spec.loader.overrides` (``--set`` splicing), :mod:`~codegen.spec.loader.docs`
(the docs table) and :mod:`~codegen.spec.loader.api` (the public loaders, re-exported here).
"""

from codegen.errors import Issue, ProblemFileError
from codegen.spec.loader.api import (
    apply_overrides,
    load_problem,
    load_problem_text,
    load_scenario,
    load_scenario_text,
    scenario_from_dict,
    spec_from_dict,
    validate_spec,
)
from codegen.spec.loader.docs import rewrite_docs, schema_markdown, update_docs
from codegen.spec.loader.keys import SCHEMA, Items, Leaf, Section

__all__ = [
    "SCHEMA",
    "Issue",
    "Items",
    "Leaf",
    "ProblemFileError",
    "Section",
    "apply_overrides",
    "load_problem",
    "load_problem_text",
    "load_scenario",
    "load_scenario_text",
    "rewrite_docs",
    "scenario_from_dict",
    "schema_markdown",
    "spec_from_dict",
    "update_docs",
    "validate_spec",
]
