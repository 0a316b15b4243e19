"""Tests of the problem-file layer: codegen.spec.models and codegen.spec.loader."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import pytest

from codegen.spec import models as S
from codegen.spec.loader import (
    SCHEMA,
    Items,
    ProblemFileError,
    Section,
    apply_overrides,
    load_problem,
    load_problem_text,
    load_scenario,
    load_scenario_text,
    rewrite_docs,
    schema_markdown,
    spec_from_dict,
    update_docs,
    validate_spec,
)

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


def issues_of(text: str, overrides=(), filename="p.yaml") -> list[str]:
    with pytest.raises(ProblemFileError) as exc:
        load_problem_text(textwrap.dedent(text), filename, overrides)
    lines = str(exc.value).splitlines()
    assert lines == [str(i) for i in exc.value.issues]
    return lines


def one_issue(text: str, overrides=()) -> str:
    lines = issues_of(text, overrides)
    assert len(lines) == 1, lines
    return lines[0]


def formation_y(na: int) -> list[float]:
    """docs/model.md: y_i = 0.5 (i - (Na + 1) / 2), i = 1..Na."""
    return [0.5 * (i - (na + 1) / 2) for i in range(1, na + 1)]


# ----------------------------------------------------------------------------- shipped files


def test_formation_equals_problem_md():
    spec = load_problem(PROBLEMS / "formation.yaml")
    assert spec.name == "formation" and spec.agents == 4
    assert spec.horizon == S.HorizonSpec(N=30, ts=0.05)
    m = spec.model
    assert (m.g, m.tau_phi, m.tau_theta, m.K_phi, m.K_theta) == (9.82, 0.5, 0.5, 1.0, 1.0)
    assert m.damping == (0.1, 0.1, 0.2)
    w = spec.weights
    assert w.Qx == (5, 5, 20, 3, 3, 3, 8, 8) and w.Qu == (5, 10, 10) and w.Qdu == (10, 25, 25)
    assert w.Qn is None and w.terminal == w.Qx
    assert spec.inputs.min == (5, -0.4, -0.4) and spec.inputs.max == (13.5, 0.4, 0.4)
    assert spec.inputs.rate_max == (0.07, 0.07)
    assert spec.u_ref == spec.inputs.resolved_reference(9.82) == (9.82, 0.0, 0.0)
    assert (spec.separation.r_safety, spec.separation.half_height) == (0.4, 1.0)
    assert spec.obstacles.capacity == 1
    # The schema defaults are the paper's solver settings (docs/model.md) ...
    sv = S.SolverSpec()
    assert (sv.method, sv.initial_penalty, sv.penalty_update_factor) == ("penalty", 10, 10)
    assert (sv.max_outer_iterations, sv.max_inner_iterations, sv.lbfgs_memory) == (4, 500, 10)
    assert (sv.tolerance, sv.infeasibility_tolerance, sv.max_time_ms) == (1e-4, 1e-3, 50.0)
    assert S.SeparationSpec().margin == 0.0 and S.ObstaclesSpec().margin == 0.0
    # ... and the shipped file carries cnmpc-gen's recommended ones on top (docs/solver.md).
    assert spec.solver == RECOMMENDED_SOLVER
    assert (spec.separation.margin, spec.obstacles.margin) == (0.1, 0.1)
    sc = spec.scenario
    assert sc.duration == 15 and sc.seed == 0
    assert sc.noise == S.NoiseSpec(position=0.01, velocity=0.005, attitude=0.001)
    ys = formation_y(4)
    assert sc.start == tuple((0.0, y, 0.0) for y in ys)
    assert [r.at for r in sc.references] == [0.0, 2.5]
    assert sc.references[0].positions == tuple((0.0, y, 1.0) for y in ys)
    assert sc.references[1].positions == tuple((6.0, y, 1.0) for y in ys)
    assert sc.obstacles == (S.Cylinder(center=(3, 0, 1), radius=0.8, height=10),)
    assert sc.reference_at(2.45) == sc.references[0].positions
    assert sc.reference_at(50 * 0.05) == sc.references[1].positions  # from step k = 50 on
    assert sc.num_steps(spec.horizon.ts) == 300


RECOMMENDED_SOLVER = S.SolverSpec(
    method="alm",
    scaling="normalized",
    initial_penalty=1000.0,
    max_penalty=1e6,
    max_outer_iterations=10,
    max_inner_iterations=150,
    warm_start_duals=True,
    unreachable_ratio=0.9,
)


def test_formation_writes_every_key():
    """formation.yaml doubles as a template: every key written explicitly, the defaults but for
    the recommended solver settings and margins."""
    spec = load_problem(PROBLEMS / "formation.yaml")
    expected = S.ProblemSpec(
        name="formation",
        solver=RECOMMENDED_SOLVER,
        separation=S.SeparationSpec(margin=0.1, vertical_margin=0.1),
        obstacles=S.ObstaclesSpec(margin=0.1),
    )
    assert dataclasses.replace(spec, scenario=None) == expected
    text = (PROBLEMS / "formation.yaml").read_text()
    for path in SCHEMA:
        if not path.startswith("scenario.") and path != "scenario":
            assert f"{path.rpartition('.')[2]}:" in text, path


def test_crossing():
    spec = load_problem(PROBLEMS / "crossing.yaml")
    assert (spec.name, spec.agents, spec.solver.max_outer_iterations) == ("crossing", 4, 10)
    assert spec.solver == RECOMMENDED_SOLVER
    assert spec.obstacles.capacity == 1 and spec.scenario.obstacles == ()
    sc = spec.scenario
    assert sc.duration == 10
    start = ((2, 0, 1), (-2, 0, 1), (0, 2, 1), (0, -2, 1))
    assert sc.start == start
    assert len(sc.references) == 1 and sc.references[0].at == 0
    assert sc.references[0].positions == tuple((-x, -y, z) for x, y, z in start)


def test_obstacle_course():
    spec = load_problem(PROBLEMS / "obstacle_course.yaml")
    assert (spec.name, spec.agents, spec.obstacles.capacity) == ("obstacle_course", 6, 4)
    sc = spec.scenario
    assert sc.duration == 20
    assert sc.start == tuple((0.0, 0.6 * (i - 3.5), 1.0) for i in range(1, 7))
    assert sc.references[0].positions == tuple((16.0, 0.6 * (i - 3.5), 1.0) for i in range(1, 7))
    assert [o.as_param() for o in sc.obstacles] == [
        (4, 0.5, 1, 0.6, 10),
        (7, -0.9, 1, 0.7, 10),
        (10, 0.4, 1, 0.9, 10),
        (13, -0.5, 1, 0.5, 10),
    ]


def test_minimal_file_is_all_defaults():
    assert load_problem_text("name: x\n") == S.ProblemSpec(name="x")
    assert S.ProblemSpec(name="x").agents == 4


# ----------------------------------------------------------------------------- line generator


@pytest.mark.parametrize("na", [2, 9])
def test_line_generator_reproduces_formation(na):
    spec = load_problem(PROBLEMS / "formation.yaml", [f"agents={na}"])
    assert spec.agents == na
    assert spec.scenario.start == tuple((0.0, y, 0.0) for y in formation_y(na))
    assert spec.scenario.references[1].positions == tuple((6.0, y, 1.0) for y in formation_y(na))
    assert S.line_positions((0, 0, 0), (0, 1, 0), 0.5, na) == spec.scenario.start


def test_line_generator_defaults_and_axis():
    text = """
        name: x
        agents: 3
        scenario:
          duration: 1
          start: {line: {center: [1, 2, 3]}}
          references: [{at: 0, positions: {line: {center: [0, 0, 1], axis: [2, 0, 0],
                                                  spacing: 1}}}]
        """
    sc = load_problem_text(textwrap.dedent(text)).scenario
    assert sc.start == ((1, 1.5, 3), (1, 2, 3), (1, 2.5, 3))
    assert sc.references[0].positions == ((-2, 0, 1), (0, 0, 1), (2, 0, 1))


# ----------------------------------------------------------------------------- error messages


@pytest.mark.parametrize(
    "text, expected",
    [
        ("name: x\nagents: true\n", "p.yaml:2: agents: expected an integer, got boolean true"),
        ("name: x\nagents: 0\n", "p.yaml:2: agents: must be >= 1, got 0"),
        (
            "name: x\nhorizon:\n  N: 30.0\n",
            "p.yaml:3: horizon.N: expected an integer, got number 30.0",
        ),
        ("name: x\nhorizon:\n  ts: 0\n", "p.yaml:3: horizon.ts: must be > 0, got 0.0"),
        (
            "name: x\nhorizon:\n  ts: '0.1'\n",
            "p.yaml:3: horizon.ts: expected a number, got string '0.1'",
        ),
        ("name: x\nmodel: {g: .nan}\n", "p.yaml:2: model.g: must be finite, got .nan"),
        ("name: x\nmodel:\n  tau_phi: -1\n", "p.yaml:3: model.tau_phi: must be > 0, got -1.0"),
        (
            "name: x\nweights:\n  Qx: [5, 5, 20, 3, 3, 3, 8]\n",
            "p.yaml:3: weights.Qx: expected 8 values, got 7",
        ),
        (
            "name: x\nweights:\n  Qu: [5, -1, 10]\n",
            "p.yaml:3: weights.Qu[1]: must be >= 0, got -1.0",
        ),
        (
            "name: x\nweights:\n  Qu: 5\n",
            "p.yaml:3: weights.Qu: expected a list of 3 values, got integer 5",
        ),
        (
            "name: x\ninputs:\n  min: [5, 0.5, -0.4]\n",
            "p.yaml:3: inputs.min[1]: must be < inputs.max[1] (0.4), got 0.5",
        ),
        (
            "name: x\nsolver:\n  penalty_update_factor: 1\n",
            "p.yaml:3: solver.penalty_update_factor: must be > 1, got 1.0",
        ),
        (
            "name: x\nsolver:\n  initial_tolerance: 0\n",
            "p.yaml:3: solver.initial_tolerance: must be > 0, got 0.0",
        ),
        (
            "name: x\nsolver:\n  max_gradient_evaluations: 0\n",
            "p.yaml:3: solver.max_gradient_evaluations: must be >= 1, got 0",
        ),
        (
            "name: x\nsolver:\n  cap_stationarity_tolerance: 0\n",
            "p.yaml:3: solver.cap_stationarity_tolerance: must be > 0, got 0.0",
        ),
        (
            "name: x\nsolver:\n  stationarity_tolerance: -1\n",
            "p.yaml:3: solver.stationarity_tolerance: must be > 0, got -1.0",
        ),
        (
            "name: x\nsolver:\n  lbfgs_memory: 0\n",
            "p.yaml:3: solver.lbfgs_memory: must be >= 1, got 0",
        ),
        (
            "name: x\nsolver:\n  scaling: normalised\n",
            "p.yaml:3: solver.scaling: unknown value 'normalised'; did you mean 'normalized'? "
            "(one of: none, normalized)",
        ),
        ("name: x\nserver:\n  port: 0\n", "p.yaml:3: server.port: must be >= 1, got 0"),
        ("name: x\nsolver:\n  threads: 0\n", "p.yaml:3: solver.threads: must be >= 1, got 0"),
        ("name: x\nsolver:\n  threads: 65\n", "p.yaml:3: solver.threads: must be <= 64, got 65"),
        (
            "name: x\nserver:\n  ip: 300.1.1.1\n",
            "p.yaml:3: server.ip: not a valid IPv4 or IPv6 address: '300.1.1.1' "
            "(use a literal such as 127.0.0.1, 0.0.0.0 or ::1, not a host name)",
        ),
        (
            "name: 2fast\n",
            "p.yaml:1: name: must match [A-Za-z][A-Za-z0-9_]* (a letter, then "
            "letters, digits or _), got '2fast'",
        ),
        ("agents: 3\n", "p.yaml:1: name: required key is missing"),
        ("name: x\nhorizon: 5\n", "p.yaml:2: horizon: expected a mapping of keys, got integer 5"),
        ("name: x\nname: y\n", "p.yaml:2: name: duplicate key 'name'"),
        ("name: [x\n", "p.yaml:2: YAML syntax error: expected ',' or ']', but got '<stream end>'"),
        ("- 1\n", "p.yaml:1: expected a mapping of keys at the top level, got a list"),
    ],
)
def test_error_message(text, expected):
    assert one_issue(text) == expected


def test_yaml_float_without_dot_and_int_for_float():
    spec = load_problem_text("name: x\nsolver: {tolerance: 1e-6, initial_penalty: 3}\n")
    assert spec.solver.tolerance == 1e-6 and isinstance(spec.solver.initial_penalty, float)
    assert spec.to_dict()["solver"]["initial_penalty"] == 3.0


def test_ipv6_and_nullables():
    spec = load_problem_text(
        "name: x\nserver: {ip: '::1', token: s3cret}\n"
        "solver: {max_time_ms: null}\nweights: {Qn: [1,1,1,1,1,1,1,1]}\n"
    )
    assert spec.server.ip == "::1" and spec.server.token == "s3cret"
    assert spec.solver.max_time_ms is None and spec.weights.terminal == (1.0,) * 8


def test_unknown_keys_did_you_mean():
    lines = issues_of("""\
        name: x
        horizn: {N: 3}
        solver:
          max_outer_iteration: 5
          N: 3
          qqq: 1
        weights: {qx: [1, 1, 1, 1, 1, 1, 1, 1]}
        """)
    assert lines == [
        "p.yaml:2: horizn: unknown key 'horizn'; did you mean 'horizon'?",
        "p.yaml:4: solver.max_outer_iteration: unknown key 'max_outer_iteration'; "
        "did you mean 'max_outer_iterations'?",
        "p.yaml:5: solver.N: unknown key 'N' here; did you mean 'horizon.N'?",
        "p.yaml:6: solver.qqq: unknown key 'qqq' (valid keys: method, initial_penalty, "
        "penalty_update_factor, max_penalty, max_outer_iterations, max_inner_iterations, "
        "max_gradient_evaluations, tolerance, initial_tolerance, stationarity_tolerance, "
        "cap_stationarity_tolerance, infeasibility_tolerance, lbfgs_memory, max_time_ms, "
        "threads, scaling, warm_start_duals, unreachable_ratio)",
        "p.yaml:7: weights.qx: unknown key 'qx'; did you mean 'Qx'?",
    ]


def test_all_issues_collected_in_file_order():
    lines = issues_of("""\
        name: bad-name
        agents: 2
        horizon: {N: 0, ts: -1}
        weights:
          Qx: [1, 2]
          Qdu: [1, x, 1]
        solver: {method: foo, tolerance: .inf}
        """)
    assert [line.split(": ")[0:2] for line in lines] == [
        ["p.yaml:1", "name"],
        ["p.yaml:3", "horizon.N"],
        ["p.yaml:3", "horizon.ts"],
        ["p.yaml:5", "weights.Qx"],
        ["p.yaml:6", "weights.Qdu[1]"],
        ["p.yaml:7", "solver.method"],
        ["p.yaml:7", "solver.tolerance"],
    ]


# ----------------------------------------------------------------------------- scenario errors


SCEN = """\
    name: x
    agents: 2
    scenario:
      duration: 5
      start: [[0, 0, 0], [1, 0, 0]]
      references:
        - at: 0
          positions: [[0, 0, 1], [1, 0, 1]]
    """


def test_scenario_minimal_and_defaults():
    sc = load_problem_text(textwrap.dedent(SCEN)).scenario
    assert sc.seed == 0 and sc.noise == S.NoiseSpec() and sc.obstacles == ()
    assert sc.outer_iterations is None


def test_scenario_errors():
    text = textwrap.dedent(SCEN) + (
        "    - at: 3\n"
        "      positions: {line: {center: [0, 0, 1], spacing: 0, axes: [1, 0, 0]}}\n"
        "    - at: 2\n"
        "      positions: [[0, 0, 1]]\n"
        "  obstacles:\n"
        "    - {center: [3, 0, 1], radius: 0.8, height: 10}\n"
        "    - {center: [3, 0], radius: 0, hight: 1}\n"
        "  noise: {position: -0.1}\n"
        "  seed: 1.5\n"
    )
    lines = issues_of(text)
    assert lines == [
        "p.yaml:10: scenario.references[1].positions.line.axes: unknown key 'axes'; "
        "did you mean 'axis'?",
        "p.yaml:10: scenario.references[1].positions.line.spacing: must be > 0, got 0.0",
        "p.yaml:11: scenario.references[2].at: must be later than the previous change (at 3.0),"
        " got 2.0",
        "p.yaml:12: scenario.references[2].positions: expected 2 positions (one [x, y, z] per "
        "agent, agents = 2), got 1",
        "p.yaml:13: scenario.obstacles: 2 obstacles but obstacles.capacity is 1",
        "p.yaml:15: scenario.obstacles[1].hight: unknown key 'hight'; did you mean 'height'?",
        "p.yaml:15: scenario.obstacles[1].center: expected 3 values, got 2",
        "p.yaml:15: scenario.obstacles[1].radius: must be > 0, got 0.0",
        "p.yaml:15: scenario.obstacles[1].height: required key is missing",
        "p.yaml:16: scenario.noise.position: must be >= 0, got -0.1",
        "p.yaml:17: scenario.seed: expected an integer, got number 1.5",
    ]


def test_scenario_first_reference_at_zero_and_required_keys():
    assert one_issue(textwrap.dedent(SCEN).replace("at: 0", "at: 0.5")) == (
        "p.yaml:7: scenario.references[0].at: the first reference change must be at 0, got 0.5"
    )
    assert issues_of("name: x\nscenario: {seed: 1}\n") == [
        f"p.yaml:2: scenario.{k}: required key is missing"
        for k in ("duration", "start", "references")
    ]
    assert one_issue(
        "name: x\nscenario:\n  duration: 1\n  start: {line: {center: [0,0,0]}}\n  references: []\n"
    ) == ("p.yaml:5: scenario.references: expected at least 1 entry, got 0")


def test_scenario_coincident_start():
    text = textwrap.dedent(SCEN).replace("[1, 0, 0]]", "[0, 0, 0]]")
    assert one_issue(text) == (
        "p.yaml:5: scenario.start: agents 0 and 1 start at the same position [0.0, 0.0, 0.0]"
    )


# ------------------------------------------------------------ a changing world (issue 29)

WORLD = (
    SCEN.rstrip()
    + """
      obstacles:
        - {center: [3, 0, 1], radius: 0.5, height: 4, velocity: [0.2, -0.1], motion: random_turn}
      trajectories:
        - kind: waypoints
          waypoints: [[0, 0, 0, 1], [2, 1, 0, 1]]
        - {kind: circle, center: [0, 0, 1], radius: 1.5, speed: 0.5, direction: -1}
      events:
        - {t: 1.0, agent: 0, action: leave}
        - {t: 1.0, agent: 1, action: leave}
        - {t: 2.5, agent: 0, action: join, position: [0, 2, 1]}
        - {t: 3.0, agent: 1, action: join}
    """
)


def test_world_keys_load():
    sc = load_problem_text(textwrap.dedent(WORLD)).scenario
    assert sc.obstacles[0].velocity == (0.2, -0.1) and sc.obstacles[0].motion == "random_turn"
    assert sc.obstacle_prediction == "velocity"
    assert [t.kind for t in sc.trajectories] == ["waypoints", "circle"]
    assert sc.trajectories[0].waypoints == ((0, 0, 0, 1), (2, 1, 0, 1))
    assert sc.trajectories[1].direction == -1
    assert [(e.t, e.agent, e.action, e.position) for e in sc.events] == [
        (1.0, 0, "leave", None),
        (1.0, 1, "leave", None),
        (2.5, 0, "join", (0.0, 2.0, 1.0)),
        (3.0, 1, "join", None),
    ]
    assert load_problem_text(textwrap.dedent(SCEN)).scenario.events == ()


def test_world_obstacle_prediction_key():
    text = textwrap.dedent(WORLD).replace(
        "  trajectories:", "  obstacle_prediction: still\n  trajectories:"
    )
    assert load_problem_text(text).scenario.obstacle_prediction == "still"
    bad = text.replace("prediction: still", "prediction: stil")
    assert "did you mean 'still'?" in one_issue(bad)


def test_world_trajectory_count_must_match_agents():
    text = textwrap.dedent(WORLD)
    assert (
        one_issue(
            text,
            [
                "agents=3",
                "scenario.start=[[0,0,0],[1,0,0],[2,0,0]]",
                "scenario.references=[{at: 0, positions: [[0,0,1],[1,0,1],[2,0,1]]}]",
            ],
        )
        == "p.yaml:11: scenario.trajectories: 2 trajectories for 3 agents: give none or"
        " exactly one per agent"
    )


def test_world_waypoints_ordered_from_zero():
    text = textwrap.dedent(WORLD).replace(
        "[[0, 0, 0, 1], [2, 1, 0, 1]]", "[[-1, 0, 0, 1], [2, 1, 0, 1], [2, 0, 0, 1]]"
    )
    assert issues_of(text) == [
        "p.yaml:13: scenario.trajectories[0].waypoints[0][0]: must be >= 0, got -1",
        "p.yaml:13: scenario.trajectories[0].waypoints[2][0]: waypoint times must increase"
        " strictly: 2 after 2",
    ]


def test_world_waypoints_needed_direction_nonzero():
    text = textwrap.dedent(WORLD).replace("      waypoints: [[0, 0, 0, 1], [2, 1, 0, 1]]\n", "")
    text = text.replace("direction: -1", "direction: 0")
    assert issues_of(text) == [
        "p.yaml:12: scenario.trajectories[0].waypoints: kind waypoints needs at least one"
        " [t, x, y, z] row",
        "p.yaml:13: scenario.trajectories[1].direction: must be 1 or -1, got 0",
    ]
    empty = textwrap.dedent(WORLD).replace("[[0, 0, 0, 1], [2, 1, 0, 1]]", "[]")
    assert one_issue(empty) == (
        "p.yaml:13: scenario.trajectories[0].waypoints: kind waypoints needs at least one"
        " [t, x, y, z] row"
    )


def test_world_events_checked():
    text = textwrap.dedent(WORLD)
    text = text.replace("{t: 1.0, agent: 1, action: leave}", "{t: 0.5, agent: 1, action: leave}")
    text = text.replace("{t: 3.0, agent: 1, action: join}", "{t: 3.0, agent: 2, action: join}")
    text += "    - {t: 4, agent: 0, action: join}\n"
    assert issues_of(text) == [
        "p.yaml:17: scenario.events[1].t: events must be in time order: 0.5 comes after 1.0",
        "p.yaml:19: scenario.events[3].agent: agent 2 does not exist: there are 2 agents (0..1)",
        "p.yaml:20: scenario.events[4].action: agent 0 cannot join: it is in the swarm (all"
        " start active)",
    ]
    twice = textwrap.dedent(WORLD).replace(
        "{t: 2.5, agent: 0, action: join, position: [0, 2, 1]}", "{t: 2.5, agent: 0, action: leave}"
    )
    assert one_issue(twice) == (
        "p.yaml:18: scenario.events[2].action: agent 0 cannot leave: it is already out"
    )


@pytest.mark.parametrize("bad", [".inf", ".nan"])
def test_world_obstacle_velocity_finite(bad):
    text = textwrap.dedent(WORLD).replace("velocity: [0.2, -0.1]", f"velocity: [0.2, {bad}]")
    assert (
        one_issue(text)
        == f"p.yaml:10: scenario.obstacles[0].velocity[1]: must be finite, got {bad}"
    )


def test_scenario_capacity_follows_overrides():
    path = PROBLEMS / "obstacle_course.yaml"
    with pytest.raises(ProblemFileError) as exc:
        load_problem(path, ["obstacles.capacity=2"])
    line = next(
        k for k, t in enumerate(path.read_text().splitlines(), 1) if t.startswith("  obstacles:")
    )
    assert str(exc.value) == (
        f"{path}:{line}: scenario.obstacles: 4 obstacles but obstacles.capacity is 2"
    )


def test_explicit_positions_must_match_agents():
    path = PROBLEMS / "crossing.yaml"
    with pytest.raises(ProblemFileError) as exc:
        load_problem(path, ["agents=5"])
    assert [i.path for i in exc.value.issues] == [
        "scenario.start",
        "scenario.references[0].positions",
    ]
    assert "expected 5 positions" in exc.value.issues[0].message
    line = next(
        k for k, t in enumerate(path.read_text().splitlines(), 1) if t.startswith("  start:")
    )
    assert exc.value.issues[0].location == f"{path}:{line}"


def test_separate_scenario_file(tmp_path):
    problem = load_problem(PROBLEMS / "formation.yaml")
    f = tmp_path / "swap.yaml"
    f.write_text(
        "duration: 8\nstart: {line: {center: [0, 0, 1]}}\nreferences:\n"
        "  - {at: 0, positions: {line: {center: [0, 0, 1], axis: [0, -1, 0]}}}\n"
    )
    sc = load_scenario(f, problem, ["scenario.seed=7"])
    assert sc.duration == 8 and sc.seed == 7
    assert sc.references[0].positions == tuple(reversed(sc.start))
    spec = load_problem(PROBLEMS / "formation.yaml", ["scenario.seed=3"], scenario=f)
    assert spec.scenario == dataclasses.replace(sc, seed=3)
    f.write_text("duration: 8\nstart: [[0, 0, 1]]\nreferences: [{at: 0, positions: [[0,0,1]]}]\n")
    with pytest.raises(ProblemFileError) as exc:
        load_scenario(f, problem, ["agents=3"])
    assert str(exc.value).splitlines() == [
        f"{f}:2: scenario.start: expected 4 positions (one [x, y, z] per agent, agents = 4), got 1",
        f"{f}:3: scenario.references[0].positions: expected 4 positions (one [x, y, z] per "
        "agent, agents = 4), got 1",
        "--set agents=3: agents: only scenario.* keys can be set here",
    ]
    assert (
        load_scenario_text(
            "scenario:\n  duration: 1\n  start: {line: {center: [0,0,0]}}\n"
            "  references: [{at: 0, positions: {line: {center: [0,0,1]}}}]\n",
            "s.yaml",
            problem,
        ).duration
        == 1
    )


# ----------------------------------------------------------------------------- overrides


def test_overrides_are_typed():
    spec = load_problem(
        PROBLEMS / "formation.yaml",
        [
            "agents=9",
            "solver.max_outer_iterations=5",
            "weights.Qx=[1,2,3,4,5,6,7,8]",
            "solver.max_time_ms=null",
            "solver.tolerance=1e-5",
            "name=other",
            "scenario.obstacles[0].radius=1.2",
            "weights.Qu[0]=7",
            "server.token=abc",
            "inputs.reference=[9.82, 0, 0]",
            "solver.max_outer_iterations=6",
        ],
    )
    assert spec.agents == 9 and spec.solver.max_outer_iterations == 6  # applied in order
    assert spec.weights.Qx == (1, 2, 3, 4, 5, 6, 7, 8) and spec.weights.Qu == (7, 10, 10)
    assert spec.solver.max_time_ms is None and spec.solver.tolerance == 1e-5
    assert spec.name == "other" and spec.scenario.obstacles[0].radius == 1.2
    assert spec.server.token == "abc" and spec.inputs.reference == (9.82, 0, 0)
    assert spec.scenario is not None and len(spec.scenario.start) == 9
    assert load_problem(PROBLEMS / "formation.yaml", ["scenario=null"]).scenario is None
    s2 = load_problem_text("name: x\n", overrides=["horizon.N=10"])
    assert s2.horizon == S.HorizonSpec(N=10)


def test_override_errors():
    lines = issues_of(
        "name: x\nhorizon: 5\n",
        [
            "agents=nine",
            "agents=true",
            "weights.Qx=[1,2,3,4,5,6,7]",
            "solver.max_outer_iteratons=3",
            "max_outer_iterations=3",
            "noequals",
            "a..b=1",
            "horizon.N=3",
            "solver.method=[",
            "scenario.obstacles[0].radius=1",
            "server.port=70000",
        ],
    )
    assert lines == [
        "p.yaml:2: horizon: expected a mapping of keys, got integer 5",
        "--set agents=true: agents: expected an integer, got boolean true",
        "--set weights.Qx=[1,2,3,4,5,6,7]: weights.Qx: expected 8 values, got 7",
        "--set solver.max_outer_iteratons=3: solver.max_outer_iteratons: unknown key; "
        "did you mean 'solver.max_outer_iterations'?",
        "--set max_outer_iterations=3: max_outer_iterations: unknown key; "
        "did you mean 'solver.max_outer_iterations'?",
        "--set noequals: expected KEY=VALUE, e.g. --set agents=9",
        "--set a..b=1: a..b: not a key path (use dotted names such as "
        "solver.max_outer_iterations, [i] for list entries)",
        "--set horizon.N=3: horizon.N: cannot set it: 'horizon' is not a mapping (see p.yaml:2)",
        "--set solver.method=[: solver.method: YAML syntax error: expected the node content, "
        "but found '<stream end>'",
        "--set scenario.obstacles[0].radius=1: scenario.obstacles[0].radius: "
        "'scenario.obstacles' has no entries to index",
        "--set server.port=70000: server.port: must be <= 65535, got 70000",
    ]
    # the first override was replaced by the second one, so it is not reported


def test_apply_overrides_on_spec():
    spec = load_problem(PROBLEMS / "crossing.yaml")
    out = apply_overrides(spec, ["solver.tolerance=1e-5", "scenario.seed=2"])
    assert out.solver.tolerance == 1e-5 and out.scenario.seed == 2
    with pytest.raises(ProblemFileError) as exc:
        apply_overrides(spec, ["solver.lbfgs_memory=0"])
    assert str(exc.value) == (
        "--set solver.lbfgs_memory=0: solver.lbfgs_memory: must be >= 1, got 0"
    )


# ----------------------------------------------------------------------------- to_dict / schema


@pytest.mark.parametrize("name", ["formation", "crossing", "obstacle_course"])
def test_to_dict_json_and_stable(name):
    spec = load_problem(PROBLEMS / f"{name}.yaml")
    d = spec.to_dict()
    text = json.dumps(d, sort_keys=True, allow_nan=False)
    assert json.loads(text) == d
    assert spec.canonical_json() == json.dumps(d, sort_keys=True, separators=(",", ":"))
    again = load_problem(PROBLEMS / f"{name}.yaml")
    assert again.canonical_json() == spec.canonical_json()
    assert spec_from_dict(d) == spec and validate_spec(spec) == spec
    assert list(d) == [f.name for f in dataclasses.fields(S.ProblemSpec)]


def test_to_dict_independent_of_number_spelling():
    a = load_problem_text("name: x\nmodel: {g: 10}\nweights: {Qu: [5, 10, 10]}\n")
    b = load_problem_text("name: x\nmodel: {g: 10.0}\nweights: {Qu: [5.0, 1.0e1, 10]}\n")
    assert a.canonical_json() == b.canonical_json()
    assert S.ProblemSpec(name="x", model=S.ModelSpec(g=10)).to_dict() == a.to_dict()


def test_replace_and_validate():
    spec = load_problem(PROBLEMS / "formation.yaml")
    r = spec.replace(solver__max_outer_iterations=7, separation__margin=0.05)
    assert r.solver.max_outer_iterations == 7 and r.separation.planning_radius == 0.45
    assert r.model == spec.model
    with pytest.raises(ProblemFileError) as exc:
        validate_spec(spec.replace(horizon__ts=-1.0))
    assert str(exc.value) == "<spec>: horizon.ts: must be > 0, got -1.0"
    with pytest.raises(TypeError):
        S.HorizonSpec(N=True)


def test_planning_helpers():
    assert S.ObstaclesSpec(margin=0.1).planning_radius(0.0) == 0.0
    assert S.ObstaclesSpec(margin=0.1).planning_radius(0.8) == pytest.approx(0.9)
    assert S.InputsSpec(reference=(9, 0, 0)).resolved_reference(9.82) == (9, 0, 0)


def _sections() -> dict[str, type]:
    out = {"": S.ProblemSpec}
    for path, entry in SCHEMA.items():
        if isinstance(entry, Section):
            out[path] = entry.cls
        elif isinstance(entry, Items):
            out[path + "[]"] = entry.cls
    return out


def test_schema_matches_dataclasses():
    for prefix, cls in _sections().items():
        keys = [
            p.rpartition(".")[2] for p in SCHEMA if p.rpartition(".")[0] == prefix and p != prefix
        ]
        assert keys == [f.name for f in dataclasses.fields(cls)], prefix


def test_docs_up_to_date():
    doc = (ROOT / "docs" / "problem-file.md").read_text()
    assert update_docs(doc) == doc, "run: cnmpc-gen keys --write-docs docs/problem-file.md"
    assert schema_markdown() in doc
    for path in SCHEMA:
        assert f"| `{path}` |" in doc


def test_keys_write_docs_rewrites_the_table_between_the_markers(tmp_path):
    from click.testing import CliRunner

    from cli import main
    from codegen.spec.loader.docs import DOCS_BEGIN, DOCS_END

    doc = tmp_path / "keys.md"
    doc.write_text(f"# Keys\n\n{DOCS_BEGIN}\nstale\n{DOCS_END}\nafter\n")
    assert rewrite_docs(doc) == doc
    text = doc.read_text()
    assert text == f"# Keys\n\n{DOCS_BEGIN}\n\n{schema_markdown()}\n{DOCS_END}\nafter\n"
    doc.write_text(f"{DOCS_BEGIN}\n{DOCS_END}\n")
    res = CliRunner().invoke(main, ["keys", "--write-docs", str(doc)])
    assert res.exit_code == 0 and res.output == f"rewrote the key table in {doc}\n"
    assert doc.read_text() == f"{DOCS_BEGIN}\n\n{schema_markdown()}\n{DOCS_END}\n"
    res = CliRunner().invoke(main, ["keys", "--write-docs", str(tmp_path / "none.md")])
    assert res.exit_code == 2
    assert res.output == f"error: {tmp_path / 'none.md'}: No such file or directory\n"


def test_unreachable_ratio_is_checked():
    assert S.SolverSpec().unreachable_ratio is None  # the paper: never
    for bad, why in (("1.0", "must be < 1"), ("0", "must be > 0"), ("yes", "expected")):
        lines = issues_of(f"""\
            name: x
            solver: {{unreachable_ratio: {bad}}}
            """)
        assert len(lines) == 1 and lines[0].startswith("p.yaml:2: solver.unreachable_ratio:")
        assert why in lines[0], lines
