"""The JSON Schemas of problem and scenario files (codegen.spec.json_schema) and YAML 1.2.

Editors read YAML 1.2 and validate it against problems/*.schema.json; the loader must read the
same values and the schema must reject what the loader rejects, wherever JSON Schema can say it.
Files are read here with ruamel.yaml (a YAML 1.2 parser), never with PyYAML.
"""

from __future__ import annotations

import copy
import inspect
import json
import math
import re
import textwrap
from dataclasses import dataclass
from typing import Any

import jsonschema
import pytest
import test_problem_file as T
from conftest import ROOT
from ruamel.yaml import YAML

from codegen.spec import json_schema as J
from codegen.spec import loader as L
from codegen.spec.loader import (
    ProblemFileError,
    load_problem,
    load_problem_text,
    load_scenario,
    spec_from_dict,
)
from codegen.spec.loader import nodes as N
from codegen.spec.loader import values as V

PROBLEMS = ROOT / "problems"
PROBLEM_FILES = sorted(PROBLEMS.glob("*.yaml"))
SCENARIO_FILES = sorted((PROBLEMS / "scenarios").glob("*.yaml"))


def yaml12(text: str) -> Any:
    return YAML(typ="safe", pure=True).load(text)


def validator(kind: str) -> jsonschema.Draft7Validator:
    schema = json.loads((PROBLEMS / f"{kind}.schema.json").read_text())
    return jsonschema.Draft7Validator(schema, format_checker=jsonschema.FormatChecker())


def schema_errors(kind: str, data: Any) -> list[str]:
    return [
        f"{'.'.join(map(str, e.absolute_path))}: {e.message}"
        for e in validator(kind).iter_errors(data)
    ]


# ----------------------------------------------------------------------------- the files


@pytest.mark.parametrize("kind", ["problem", "scenario"])
def test_committed_schema_is_current(kind):
    path = PROBLEMS / f"{kind}.schema.json"
    assert path.read_text() == J.schema_text(kind), (
        "regenerate: python -m codegen.spec.json_schema problems (cnmpc-gen schema --write-dir)"
    )
    jsonschema.Draft7Validator.check_schema(json.loads(path.read_text()))


def test_schema_has_every_key_with_its_doc():
    """Derived, not copied: every SCHEMA entry is in the schema where its path says."""
    root = J.problem_schema()
    for path, entry in L.SCHEMA.items():
        node = root
        for part in path.split("."):
            if node.get("type") in ("array", ["array", "null"]):
                node = node["items"]
            node = node["properties"][part.removesuffix("[]")]
        assert node["description"] == entry.doc, path
    assert root["required"] == ["name"] and root["additionalProperties"] is False


def test_unknown_value_type_is_refused():
    class Odd(V.ValueType):
        def parse(self, node, path, ctx):
            return node

    with pytest.raises(TypeError, match="Odd"):
        J.value_schema(Odd())


@pytest.mark.parametrize("path", PROBLEM_FILES + SCENARIO_FILES, ids=lambda p: p.name)
def test_modeline_first_line(path):
    first = path.read_text().splitlines()[0]
    kind = "scenario" if path.parent.name == "scenarios" else "problem"
    m = re.fullmatch(r"# yaml-language-server: \$schema=(\S+)", first)
    assert m, first
    assert (path.parent / m[1]).resolve() == (PROBLEMS / f"{kind}.schema.json").resolve()


@pytest.mark.parametrize("path", PROBLEM_FILES, ids=lambda p: p.name)
def test_shipped_problem_validates_and_loader_agrees(path):
    data = yaml12(path.read_text())
    assert schema_errors("problem", data) == []
    spec = load_problem(path)
    assert spec_from_dict(data, str(path)) == spec  # the loader reads what YAML 1.2 reads
    assert schema_errors("problem", spec.to_dict()) == []  # the resolved form, too


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_shipped_scenario_validates_and_loader_agrees(path):
    data = yaml12(path.read_text())
    assert schema_errors("scenario", data) == []
    assert schema_errors("scenario", {"scenario": data}) == []
    problem = load_problem(PROBLEMS / "obstacle_course.yaml")  # 4 obstacle slots
    sc = load_scenario(path, problem.replace(agents=4) if path.stem == "crossing" else problem)
    assert schema_errors("scenario", sc.to_dict()) == []


# ----------------------------------------------------------------------------- YAML 1.2


@pytest.mark.parametrize(
    "text",
    [
        "1e-4",
        "1.0e6",
        "-2.5E+3",
        ".5",
        "1.",
        "012",
        "0o17",
        "0x1F",
        "+5",
        "yes",
        "no",
        "on",
        "off",
        "y",
        "1:30",
        "~",
        "null",
        "",
        "True",
        "FALSE",
        "tRue",
        ".inf",
        "-.Inf",
        ".NaN",
        "'1e-4'",
        "0o8",
        "1e",
        "0x",
    ],
)
def test_loader_reads_scalars_as_yaml_1_2(text):
    """PyYAML alone reads 1e-4 as a string, yes as true, 012 as 10 (YAML 1.1)."""
    expected = yaml12(f"v: {text}\n")["v"]
    node = N.compose(f"v: {text}\n", "t.yaml", 0, N.Ctx()).value["v"]
    got = node.value
    assert type(got) is type(expected), (text, got, expected)
    assert got == expected or (math.isnan(got) and math.isnan(expected))


@pytest.mark.parametrize("text", ["1_000", "0b101", "2020-01-01"])
def test_loader_keeps_to_the_core_schema(text):
    """Strings in the YAML 1.2 core schema (and to editors); ruamel.yaml reads them as a
    number or a date (its extensions), so the schema check of such a value may differ."""
    node = N.compose(f"v: {text}\n", "t.yaml", 0, N.Ctx()).value["v"]
    assert (node.tag, node.value) == ("str", text)


def test_yaml_1_2_values_in_a_file():
    spec = load_problem_text(
        "name: x\nserver: {token: yes}\nsolver: {max_penalty: 1.0e6, "
        "tolerance: 1e-4}\nhorizon: {N: 010}\n"
    )
    assert spec.server.token == "yes" and spec.horizon.N == 10
    assert (spec.solver.max_penalty, spec.solver.tolerance) == (1e6, 1e-4)
    for bad in ("solver: {tolerance: 1e-4m}", "solver: {warm_start_duals: on}"):
        with pytest.raises(ProblemFileError, match="expected"):
            load_problem_text(f"name: x\n{bad}\n")
        assert schema_errors("problem", yaml12(f"name: x\n{bad}\n"))


# ----------------------------------------------------------------------------- mutations


def _leaf_cases() -> list[tuple[str, Any]]:
    """(path, bad value) for every leaf: a wrong type, and each bound just crossed."""
    out: list[tuple[str, Any]] = []
    for path, entry in L.SCHEMA.items():
        if not isinstance(entry, L.Leaf):
            continue
        out.append((path, {"bogus": 1}))
        t = entry.type.inner if isinstance(entry.type, V.Nullable) else entry.type
        vec = t.n if isinstance(t, V.Vec) else None
        item = t.item if isinstance(t, V.Vec) else t
        if isinstance(item, (V.Float, V.Int)):
            gt, ge, lt, le = item.bounds
            for bad in (gt, None if ge is None else ge - 1, lt, None if le is None else le + 1):
                if bad is not None:
                    out.append((path, bad if vec is None else [bad] * vec))
    return out


#: Valid entries of the list keys formation.yaml leaves out (its flight has none), given the
#: number of agents, so that a leaf of an entry can be mutated: the whole list must be valid.
_ENTRIES = {
    "trajectories": lambda na: [{"kind": "circle"} for _ in range(na)],
    "events": lambda na: [{"t": 1.0, "agent": 0, "action": "leave"}],
}


def _put(doc: dict, path: str, value: Any) -> None:
    parts, root = path.split("."), doc
    for part in parts[:-1]:
        if part.endswith("[]"):
            name = part[:-2]
            if not doc.get(name):
                doc[name] = _ENTRIES[name](root["agents"])
            doc = doc[name][0]
        else:
            doc = doc.setdefault(part, {})
    doc[parts[-1]] = value


def test_mutation_entries_are_valid():
    doc = yaml12((PROBLEMS / "formation.yaml").read_text())
    for name, make in _ENTRIES.items():
        doc["scenario"][name] = make(doc["agents"])
    assert schema_errors("problem", doc) == []
    spec = spec_from_dict(copy.deepcopy(doc), "<entries>")
    assert spec.scenario is not None and len(spec.scenario.trajectories) == spec.agents


@pytest.mark.parametrize("path, bad", _leaf_cases(), ids=str)
def test_loader_and_schema_reject_the_same_leaf_values(path, bad):
    doc = yaml12((PROBLEMS / "formation.yaml").read_text())
    assert schema_errors("problem", doc) == []
    _put(doc, path, bad)
    with pytest.raises(ProblemFileError):
        spec_from_dict(copy.deepcopy(doc), "<mutated>")
    assert schema_errors("problem", doc), (path, bad)


# ----------------------------------------------------------------------------- bad YAML cases


@dataclass(frozen=True)
class Case:
    test: str
    text: str
    overrides: tuple[str, ...]
    issues: tuple[str, ...]


#: Issues of tests/test_problem_file.py that JSON Schema cannot express, by (test, key path).
NOT_EXPRESSIBLE = {
    (
        "test_error_message",
        "horizon.N",
    ): "30.0 is an integer to JSON Schema (the same JSON number as 30); the loader is stricter",
    (
        "test_error_message",
        "model.g",
    ): ".nan: JSON has no NaN, and every JSON Schema bound is false for it",
    (
        "test_error_message",
        "inputs.min[1]",
    ): "cross-key check: inputs.min < inputs.max, entry by entry",
    (
        "test_scenario_first_reference_at_zero_and_required_keys",
        "scenario.references[0].at",
    ): "order of the reference schedule (a check across list entries)",
    (
        "test_scenario_coincident_start",
        "scenario.start",
    ): "two agents at the same start position (a check across list entries)",
    (
        "test_world_waypoints_ordered_from_zero",
        "scenario.trajectories[0].waypoints[0][0]",
    ): "the first waypoint time >= 0 (only the first row's t)",
    (
        "test_world_waypoints_ordered_from_zero",
        "scenario.trajectories[0].waypoints[2][0]",
    ): "waypoint times strictly increasing (a check across list entries)",
    (
        "test_world_waypoints_needed_direction_nonzero",
        "scenario.trajectories[0].waypoints",
    ): "kind waypoints needs rows (a check across keys: kind)",
    (
        "test_world_waypoints_needed_direction_nonzero",
        "scenario.trajectories[1].direction",
    ): "direction 1 or -1: the loader's int range -1..1 without 0",
    (
        "test_world_events_checked",
        "scenario.events[1].t",
    ): "events in time order (a check across list entries)",
    (
        "test_world_events_checked",
        "scenario.events[3].agent",
    ): "agent < agents (a check across keys)",
    (
        "test_world_events_checked",
        "scenario.events[4].action",
    ): "join only when out (the schedule replayed)",
    (
        "test_world_events_checked",
        "scenario.events[2].action",
    ): "leave only when in (the schedule replayed)",
    (
        "test_world_obstacle_velocity_finite",
        "scenario.obstacles[0].velocity[1]",
    ): ".inf and .nan: JSON has neither, and a JSON Schema number accepts what YAML reads",
}
_ISSUE = re.compile(r"^[^:]+:\d+: ([A-Za-z_][\w.\[\]]*): ")


def _bad_cases(monkeypatch: pytest.MonkeyPatch) -> list[Case]:
    """Every text tests/test_problem_file.py hands to issues_of/one_issue, by running them."""
    cases: list[Case] = []
    current = [""]
    original = T.issues_of

    def recording(text, overrides=(), filename="p.yaml"):
        lines = original(text, overrides, filename)
        cases.append(Case(current[0], textwrap.dedent(text), tuple(overrides), tuple(lines)))
        return lines

    monkeypatch.setattr(T, "issues_of", recording)
    for name, fn in vars(T).items():
        if not (name.startswith("test_") and inspect.isfunction(fn)):
            continue
        current[0] = name
        params = list(inspect.signature(fn).parameters)
        marks = [m for m in getattr(fn, "pytestmark", []) if m.name == "parametrize"]
        if not params:
            fn()
        elif marks and len(marks) == 1:
            names = [n.strip() for n in marks[0].args[0].split(",")]
            if names == params:
                for values in marks[0].args[1]:
                    values = getattr(values, "values", values)
                    fn(**dict(zip(names, values if len(names) > 1 else [values], strict=True)))
    return cases


def _rejected_by_schema(text: str) -> bool:
    try:
        data = yaml12(text)
    except Exception:  # a YAML 1.2 parser rejects it (syntax error, duplicate key)
        return True
    return bool(schema_errors("problem", data))


def test_every_bad_yaml_case_is_rejected_by_the_schema(monkeypatch):
    cases = _bad_cases(monkeypatch)
    assert len({c.test for c in cases}) >= 6 and len(cases) >= 30  # the enumeration works
    used: set[tuple[str, str]] = set()
    wrong: list[str] = []
    for case in cases:
        if case.overrides:  # the file alone, if it is bad (the rest are --set issues)
            try:
                load_problem_text(case.text)
                continue
            except ProblemFileError as e:
                issues = tuple(str(i) for i in e.issues)
        else:
            issues = case.issues
        keys = {(case.test, m[1]) if (m := _ISSUE.match(i)) else (case.test, i) for i in issues}
        excluded = keys <= NOT_EXPRESSIBLE.keys()
        used |= keys & NOT_EXPRESSIBLE.keys()
        if _rejected_by_schema(case.text) == excluded:
            wrong.append(
                f"{case.test}: {'accepted' if not excluded else 'rejected (excluded)'}"
                f" {case.text!r} {list(issues)}"
            )
    assert wrong == []
    assert used == NOT_EXPRESSIBLE.keys(), "stale exclusions"
