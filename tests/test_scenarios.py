"""Scenario families (codegen.spec.scenarios) and the shipped scenario files: pure Python.

Every constraint is re-checked here in plain NumPy from the generated ScenarioSpec, not from
the generator's own bookkeeping.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from codegen.sim.plants import ModelPlant, noise_vector
from codegen.spec import models as S
from codegen.spec.layout import NX, Layout
from codegen.spec.loader import (
    ProblemFileError,
    load_problem,
    load_problem_text,
    load_scenario,
    spec_from_dict,
)
from codegen.spec.scenario_lookup import resolve_scenario, scenario_names
from codegen.spec.scenarios import (
    FAMILIES,
    ScenarioError,
    generate,
)

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
RANDOM = PROBLEMS / "random.yaml"
SEEDS = range(30)
AGENTS = range(2, 10)


@pytest.fixture(scope="module")
def specs() -> dict[int, S.ProblemSpec]:
    """problems/random.yaml for Na = 2..9 (capacity 4, default knobs)."""
    return {na: load_problem(RANDOM, [f"agents={na}"]) for na in AGENTS}


def _xy(points) -> np.ndarray:
    return np.asarray(points, float)[:, :2]


def _min_pair_distance(points) -> float:
    xy = _xy(points)
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    return float(d[np.triu_indices(len(xy), 1)].min())


def _cylinder_clearance(points, cylinders) -> float:
    """Least horizontal distance from any point to any cylinder surface (inf: none)."""
    if not cylinders:
        return math.inf
    xy = _xy(points)
    c = np.asarray([cy.center[:2] for cy in cylinders], float)
    r = np.asarray([cy.radius for cy in cylinders], float)
    return float((np.linalg.norm(xy[:, None, :] - c[None], axis=-1) - r[None]).min())


def _auto_duration(leg: float) -> float:
    return math.ceil((6.0 + leg) * 2) / 2


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_same_bytes_other_seed_other_layout(family, specs):
    spec = specs[5]
    a, b = generate(family, 11, spec), generate(family, 11, spec)
    assert a.to_dict() == b.to_dict()
    assert (
        dataclasses.replace(spec, scenario=a).canonical_json()
        == dataclasses.replace(spec, scenario=b).canonical_json()
    )
    layouts = {generate(family, s, spec).start for s in range(10)}
    assert len(layouts) == 10
    assert generate(family, 11, spec).generator == S.GeneratorSpec(family, 11)
    # resolve_scenario goes through the loader and gives exactly generate's scenario
    assert resolve_scenario(f"{family}:11", spec, RANDOM).scenario == a


def test_layout_seed_is_not_the_noise_seed(specs):
    spec = specs[4]
    noisy = spec.replace(scenario__seed=7, scenario__noise=S.NoiseSpec(position=0.02))
    a, b = generate("random", 3, spec), generate("random", 3, noisy)
    assert (a.start, a.references, a.obstacles) == (b.start, b.references, b.obstacles)
    assert (b.seed, b.noise.position) == (7, 0.02)
    r = resolve_scenario("swap:3", noisy, RANDOM).scenario
    assert (r.seed, r.noise.position, r.generator.seed) == (7, 0.02, 3)


def test_golden_layout():
    """Pins the stream: a change of the generator changes every stored scenario."""
    sc = generate("swap", 3, load_problem(RANDOM))
    assert sc.start[0] == (1.63, 1.782, 0.89)
    assert sc.description == (
        "swap:3: 4 agents fly to their antipodes across a circle of radius 2.415 m on two "
        "levels, z 0.89 m (2) and 1.911 m (2), dz 1.021 m; 1 cylinder (r 0.395 m); 11 s"
    )


# ----------------------------------------------------------------------------- constraints


@pytest.mark.parametrize("na", AGENTS)
def test_random_constraints(na, specs):
    spec = specs[na]
    k = S.RandomFamilySpec()
    counts = set()
    for seed in SEEDS:
        sc = generate("random", seed, spec)
        start, (ref,) = sc.start, sc.references
        targets = ref.positions
        assert ref.at == 0 and len(start) == len(targets) == na
        counts.add(len(sc.obstacles))
        assert 1 <= len(sc.obstacles) <= min(3, spec.obstacles.capacity)
        for pts in (start, targets):
            a = np.asarray(pts)
            assert a[:, 0].min() >= -4 and a[:, 0].max() <= 4
            assert a[:, 1].min() >= -4 and a[:, 1].max() <= 4
            assert a[:, 2].min() >= 0.5 and a[:, 2].max() <= 2.0
            assert _min_pair_distance(pts) >= k.spacing
            assert _cylinder_clearance(pts, sc.obstacles) >= k.clearance
        for c in sc.obstacles:
            assert 0.3 <= c.radius <= 0.8 and 4 <= c.height <= 10 and c.center[2] == 1.25
        for c, o in itertools.combinations(sc.obstacles, 2):
            gap = math.dist(c.center[:2], o.center[:2]) - c.radius - o.radius
            assert gap >= k.spacing
        leg = max(math.dist(p, q) for p, q in zip(start, targets, strict=True))
        assert sc.duration == _auto_duration(leg)
        assert sc.description.startswith(f"random:{seed}: {na} agents")
    assert counts == {1, 2, 3}


@pytest.mark.parametrize("na", AGENTS)
def test_swap_constraints(na, specs):
    spec = specs[na]
    k = S.SwapFamilySpec()
    dzs = []
    for seed in SEEDS:
        sc = generate("swap", seed, spec)
        start = np.asarray(sc.start)
        (ref,) = sc.references
        target = np.asarray(ref.positions)
        assert start.shape == target.shape == (na, 3)
        # each flies to its antipode, level, straight through the centre
        np.testing.assert_array_equal(target[:, :2], -start[:, :2])
        np.testing.assert_array_equal(target[:, 2], start[:, 2])
        radius = np.linalg.norm(start[:, :2], axis=1)
        assert radius.max() - radius.min() < 2e-3
        assert 2.0 - 1e-3 <= radius.mean() <= 3.0 + 1e-3
        assert _min_pair_distance(start) >= k.spacing
        # two levels in the band, half the agents on each, |dz| = half_height +- jitter
        levels = sorted(set(start[:, 2]))
        assert len(levels) == 2 and levels[0] >= 0.5 and levels[1] <= 2.0
        dz = levels[1] - levels[0]
        assert abs(dz - spec.separation.half_height) <= k.level_jitter + 1e-9
        dzs.append(dz)
        n_high = int((start[:, 2] == levels[1]).sum())
        assert abs(na - 2 * n_high) <= 1
        if na >= 3:  # a head-on pair and a pair one above the other
            same = [abs(a - b) < 1e-9 for a, b in itertools.combinations(start[:, 2], 2)]
            assert any(same) and not all(same)
        assert len(sc.obstacles) <= 1
        for c in sc.obstacles:
            off = math.hypot(*c.center[:2]) / radius.mean()
            assert 0.3 - 1e-3 <= off <= 0.6 + 1e-3 and 0.2 <= c.radius <= 0.5
            assert _cylinder_clearance([[0.0, 0.0]], [c]) >= k.clearance
        assert _cylinder_clearance(np.vstack([start, target]), sc.obstacles) >= k.clearance
        assert sc.duration == _auto_duration(2 * radius.mean()) or sc.duration == _auto_duration(
            2 * radius.max()
        )
    assert min(dzs) < 1.0 < max(dzs)  # both sides of the separation half-height


def test_swap_sometimes_has_a_cylinder(specs):
    n = [len(generate("swap", s, specs[4]).obstacles) for s in SEEDS]
    assert 0 < sum(n) < len(n)


def test_cylinders_clipped_to_capacity():
    for cap in (0, 1, 2):
        spec = load_problem(RANDOM, [f"obstacles.capacity={cap}"])
        assert all(len(generate(f, s, spec).obstacles) <= cap for f in FAMILIES for s in range(10))
    assert len(load_problem(RANDOM, ["obstacles.capacity=0"]).scenario.obstacles) == 0


def test_generated_scenario_flies_in_the_loop(specs):
    """What codegen.sim.loop does with a scenario works on generated ones: p packs, plant steps."""
    for family in FAMILIES:
        spec = specs[6]
        sc = resolve_scenario(f"{family}:1", spec, RANDOM).scenario
        lay = Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)
        x = np.zeros((spec.agents, NX))
        x[:, :3] = np.asarray(sc.start, float)
        obstacles = np.asarray([c.as_param() for c in sc.obstacles], float).reshape(-1, 5)
        u = np.tile([spec.model.g, 0.0, 0.0], (spec.agents, 1))
        plant = ModelPlant(spec.model, noise_vector(spec), np.random.default_rng(sc.seed))
        plant.reset(x)
        for step in range(3):
            x_ref = np.zeros((spec.agents, NX))
            x_ref[:, :3] = np.asarray(sc.reference_at(step * spec.horizon.ts), float)
            p = lay.pack_p(x, u, x_ref, obstacles)
            assert p.shape == (lay.n_p,) and np.all(np.isfinite(p))
            x = plant.step(u, spec.horizon.ts)
        assert sc.num_steps(spec.horizon.ts) == round(sc.duration / spec.horizon.ts)


# ----------------------------------------------------------------------------- knobs


def _knobbed(family: str, **knobs) -> S.ProblemSpec:
    sets = [f"scenario.generator.{family}.{k}={v}" for k, v in knobs.items()]
    return load_problem(RANDOM, [f"scenario.generator.family={family}", *sets])


def test_random_knobs_change_the_output():
    sc = _knobbed(
        "random",
        x="[10, 14]",
        y="[-1, 3]",
        altitude="[1.0, 1.2]",
        cylinders="[4, 4]",
        cylinder_radius="[0.2, 0.25]",
        cylinder_height="[2, 3]",
        spacing=1.2,
        clearance=0.3,
        duration=30,
    ).scenario
    pts = np.asarray(sc.start + sc.references[0].positions)
    assert pts[:, 0].min() >= 10 and pts[:, 0].max() <= 14
    assert pts[:, 1].min() >= -1 and pts[:, 1].max() <= 3
    assert pts[:, 2].min() >= 1.0 and pts[:, 2].max() <= 1.2
    assert len(sc.obstacles) == 4 and sc.duration == 30
    assert all(
        0.2 <= c.radius <= 0.25 and 2 <= c.height <= 3 and c.center[2] == 1.1 for c in sc.obstacles
    )
    assert _min_pair_distance(sc.start) >= 1.2
    assert _cylinder_clearance(pts, sc.obstacles) >= 0.3
    base = load_problem(RANDOM).scenario
    assert _knobbed("random", spacing=1.5).scenario.start != base.start


def test_swap_knobs_change_the_output():
    sc = _knobbed(
        "swap",
        radius="[3.5, 3.5]",
        altitude="[1, 3]",
        level_gap=0.5,
        level_jitter=0,
        cylinders="[1, 1]",
        cylinder_offset="[0.5, 0.5]",
        duration=9,
    ).scenario
    start = np.asarray(sc.start)
    assert np.linalg.norm(start[:, :2], axis=1) == pytest.approx(3.5, abs=1e-3)
    levels = sorted(set(start[:, 2]))
    assert levels[1] - levels[0] == pytest.approx(0.5) and 1 <= levels[0] <= levels[1] <= 3
    assert len(sc.obstacles) == 1 and sc.duration == 9
    assert math.hypot(*sc.obstacles[0].center[:2]) == pytest.approx(1.75, abs=2e-3)
    # the least radius is raised so that 9 agents stay a spacing apart: 1 / (2 sin(pi / 9))
    for seed in range(10):
        wide = load_problem(
            RANDOM,
            [
                "agents=9",
                "scenario.generator.family=swap",
                f"scenario.generator.seed={seed}",
                "scenario.generator.swap.radius=[0.5, 1.5]",
            ],
        ).scenario
        assert _min_pair_distance(wide.start) >= 1.0
        radius = np.linalg.norm(np.asarray(wide.start)[:, :2], axis=1)
        assert radius.min() >= 1 / (2 * math.sin(math.pi / 9)) - 1e-3


def test_generator_seed_key_and_family_override():
    a = load_problem(RANDOM, ["scenario.generator.seed=5"]).scenario
    assert a == generate("random", 5, load_problem(RANDOM))
    b = load_problem(RANDOM, ["scenario.generator.family=swap", "agents=7"])
    assert b.scenario.generator.name == "swap:0" and len(b.scenario.start) == 7


# ----------------------------------------------------------------------------- errors


def _issue(overrides, path=RANDOM) -> str:
    with pytest.raises(ProblemFileError) as exc:
        load_problem(path, overrides)
    assert len(exc.value.issues) == 1, str(exc.value)
    return str(exc.value)


def test_bad_names_and_seeds():
    spec = load_problem(PROBLEMS / "formation.yaml")
    expected = {
        "rand:3": "--scenario rand:3: unknown scenario family 'rand'; did you mean "
        "'random:3'? (known families: random:SEED, swap:SEED, intruder:SEED, track:SEED)",
        "random:x": "--scenario random:x: the layout seed of 'random:x' must be an integer >= "
        "0, got 'x' (e.g. random:0)",
        "swap:-1": "--scenario swap:-1: the layout seed of 'swap:-1' must be an integer >= 0, "
        "got '-1' (e.g. swap:0)",
        "swap": "--scenario swap: no scenario file or name 'swap'; for the generated family use"
        " swap:SEED (e.g. swap:0) (names: crossing, formation, grid, line_wide, "
        "obstacle_course; families: random:SEED, swap:SEED, intruder:SEED, track:SEED)",
        "nope": "--scenario nope: no scenario file or name 'nope' (names: crossing, "
        "formation, grid, line_wide, obstacle_course; families: random:SEED, swap:SEED, "
        "intruder:SEED, track:SEED)",
    }
    for name, message in expected.items():
        with pytest.raises(ProblemFileError) as exc:
            resolve_scenario(name, spec, PROBLEMS / "formation.yaml")
        assert str(exc.value) == message
    with pytest.raises(ScenarioError, match="layout seed must be an integer >= 0"):
        generate("random", -2, spec)
    with pytest.raises(ScenarioError, match="unknown family 'ring'"):
        generate("ring", 0, spec)


def test_bad_knobs_name_the_key_and_line():
    text = RANDOM.read_text()
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "cylinder_radius: [0.3" in t)
    bad = text.replace("cylinder_radius: [0.3, 0.8]", "cylinder_radius: [0.8, 0.3]")
    with pytest.raises(ProblemFileError) as exc:
        load_problem_text(bad, "r.yaml")
    assert str(exc.value) == (
        f"r.yaml:{line}: scenario.generator.random.cylinder_radius: "
        "must be [min, max] with min <= max, got [0.8, 0.3]"
    )
    assert _issue(["scenario.generator.random.spacing=0.3"]) == (
        "--set scenario.generator.random.spacing=0.3: scenario.generator.random.spacing: "
        "0.3 m is below the separation planning radius 0.5 m (separation.r_safety + "
        "separation.margin): agents would start in violation"
    )
    assert _issue(["scenario.generator.random.clearance=0.05"]).endswith(
        "scenario.generator.random.clearance: 0.05 m is below obstacles.margin 0.1 m: agents "
        "would start inside a planned cylinder"
    )
    assert _issue(
        ["scenario.generator.family=swap", "scenario.generator.swap.altitude=[1, 1.5]"]
    ).endswith(
        "scenario.generator.swap.altitude: the band [1, 1.5] m is narrower than level_gap + "
        "level_jitter = 1.1 m, so the two levels do not fit in it"
    )
    assert _issue(["scenario.generator.random.spaceing=1"]).endswith(
        "unknown key; did you mean 'scenario.generator.random.spacing'?"
    )
    with pytest.raises(
        ProblemFileError,
        match="r.yaml:[0-9]+: scenario.generator.swap.radus: "
        "unknown key 'radus'; did you mean 'radius'",
    ):
        load_problem_text(text.replace("radius: [2.0", "radus: [2.0"), "r.yaml")
    assert "scenario.generator.family: unknown value 'ring'" in _issue(
        ["scenario.generator.family=ring"]
    )
    assert "scenario.generator.random.cylinders[0]: must be >= 0, got -1" in _issue(
        ["scenario.generator.random.cylinders=[-1, 2]"]
    )


def test_too_many_agents_is_a_clear_error():
    msg = _issue(["agents=200"])
    assert msg.endswith(
        "scenario.generator.random: 200 agents at least 1 m apart (spacing) do"
        " not fit in x [-4, 4] m, y [-4, 4] m: it holds at most 93; enlarge x /"
        " y or lower spacing"
    )
    assert "scenario.generator.random: could not place 80 agents at least 1 m apart" in _issue(
        ["agents=80"]
    )
    assert _issue(["agents=30", "scenario.generator.family=swap"]).endswith(
        "scenario.generator.swap.radius: 30 agents at least 1 m apart (spacing) need a circle "
        "radius of at least 4.783 m, got at most 3 m"
    )
    spec = load_problem(PROBLEMS / "formation.yaml", ["agents=30"])
    with pytest.raises(ProblemFileError, match=r"^--scenario swap:2: scenario.generator.swap"):
        resolve_scenario("swap:2", spec)


def test_generated_keys_must_not_be_given():
    text = textwrap.dedent("""\
        name: g
        agents: 2
        scenario:
          duration: 5
          generator: {family: random, seed: 1}
        """)
    with pytest.raises(ProblemFileError) as exc:
        load_problem_text(text, "g.yaml")
    assert str(exc.value) == (
        "g.yaml:4: scenario.duration: is generated by scenario.generator (random:1); leave it "
        "out, or set scenario.generator.family: null to give it explicitly"
    )
    # without a family, start/references/duration stay required
    with pytest.raises(ProblemFileError, match="scenario.start: required key is missing"):
        load_problem_text("name: g\nscenario:\n  duration: 5\n  generator: {seed: 1}\n")


# ----------------------------------------------------------------------------- shipped files


def test_random_yaml_loads():
    spec = load_problem(RANDOM)
    formation = load_problem(PROBLEMS / "formation.yaml")
    assert spec.obstacles.capacity >= 4
    # the recommended settings, plus the stationarity test at the penalty cap (docs/solver.md)
    assert spec.solver.cap_stationarity_tolerance == 100.0
    assert formation.solver.cap_stationarity_tolerance is None
    assert dataclasses.replace(spec.solver, cap_stationarity_tolerance=None) == formation.solver
    assert spec.separation == formation.separation
    assert spec.obstacles.margin == formation.obstacles.margin
    sc = spec.scenario
    assert sc.generator == S.GeneratorSpec("random", 0)  # every knob at its default
    assert sc.noise == S.NoiseSpec() and sc.seed == 0
    assert sc == generate("random", 0, spec)
    assert spec_from_dict(spec.to_dict()) == spec  # a stored spec (log.json) round-trips
    six = load_problem(RANDOM, ["agents=6"])
    assert len(six.scenario.start) == 6
    minimal = load_problem_text("name: g\nagents: 3\nscenario: {generator: {family: swap}}\n")
    assert minimal.scenario == generate("swap", 0, load_problem_text("name: g\nagents: 3\n"))


@pytest.mark.parametrize("name", ["formation", "crossing", "obstacle_course"])
def test_shipped_scenarios_match_the_problem_files(name):
    spec = load_problem(PROBLEMS / f"{name}.yaml")
    assert load_scenario(PROBLEMS / "scenarios" / f"{name}.yaml", spec) == spec.scenario
    out = resolve_scenario(name, spec.replace(scenario=None), PROBLEMS / f"{name}.yaml")
    assert out == spec


def test_named_scenario_on_another_problem():
    assert scenario_names() == ["crossing", "formation", "grid", "line_wide", "obstacle_course"]
    formation = load_problem(PROBLEMS / "formation.yaml")
    crossing = resolve_scenario("crossing", formation)
    assert crossing.scenario == load_problem(PROBLEMS / "crossing.yaml").scenario
    assert (
        resolve_scenario(
            "crossing", formation, overrides=["agents=4", "scenario.seed=9"]
        ).scenario.seed
        == 9
    )
    with pytest.raises(ProblemFileError, match="4 obstacles but obstacles.capacity is 1"):
        resolve_scenario("obstacle_course", formation)
    path = PROBLEMS / "scenarios" / "crossing.yaml"
    assert resolve_scenario(str(path), formation).scenario == crossing.scenario


def test_grid_generator_places_a_centred_block():
    spec = resolve_scenario(
        "grid", load_problem(PROBLEMS / "formation.yaml", ["agents=7"]), overrides=["agents=7"]
    )
    start = np.asarray(spec.scenario.start)
    assert start.shape == (7, 3) and np.all(start[:, 2] == 0.0)
    # 3 columns along y, 3 rows along -x: rows at x = 0.5, 0, -0.5; the last row one agent.
    np.testing.assert_allclose(start[:3], [[0.5, -0.5, 0], [0.5, 0, 0], [0.5, 0.5, 0]])
    np.testing.assert_allclose(start[6], [-0.5, -0.5, 0])
    d = np.linalg.norm(start[:, None, :2] - start[None, :, :2], axis=-1)
    assert d[np.triu_indices(7, 1)].min() == pytest.approx(0.5)
    text = (PROBLEMS / "formation.yaml").read_text()
    with pytest.raises(ProblemFileError, match=r"grid.colums.*did you mean 'columns'"):
        load_problem_text(
            text.replace(
                "start:\n    line: {center: [0, 0, 0], axis: [0, 1, 0], spacing: 0.5}",
                "start:\n    grid: {center: [0, 0, 0], colums: 2}",
            ),
            "g.yaml",
        )
    with pytest.raises(ProblemFileError, match="exactly one of the keys 'line', 'grid'"):
        load_problem_text(
            text.replace(
                "start:\n    line: {center: [0, 0, 0], axis: [0, 1, 0], spacing: 0.5}",
                "start:\n    line: {center: [0, 0, 0]}\n    grid: {center: [0, 0, 0]}",
            ),
            "g.yaml",
        )
