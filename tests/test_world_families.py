"""The families of a changing world (intruder:SEED, track:SEED) and the shipped problems that
fly them; random:SEED and swap:SEED stay byte-identical. Pure Python: every constraint is
re-checked here in NumPy from the generated ScenarioSpec, not from the generator's bookkeeping.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from codegen.spec import models as S
from codegen.spec.loader import ProblemFileError, load_problem
from codegen.spec.scenario_lookup import resolve_scenario
from codegen.spec.scenarios import ScenarioError, generate
from codegen.spec.world_families import (
    CROSSING_SHARE,
    closest_approach,
    paths_cross,
    trajectory_point,
)

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
SEEDS = range(20)

#: sha256 of the random:SEED and swap:SEED scenario dicts (problems/random.yaml, Na 3, 4, 6,
#: seeds 0-19, generator knobs of the later families and the later scenario.obstacle_prediction
#: key dropped), computed at 1f63510, before the intruder and track families landed.
PINNED_RANDOM_SWAP = "aea25f5f15d27a7d4c13c0d7bb8ad1ca703dfb73bd0aa75713f965820c5e29af"


@pytest.fixture(scope="module")
def base() -> S.ProblemSpec:
    return load_problem(PROBLEMS / "random.yaml")


def test_random_and_swap_are_byte_identical(base):
    h = hashlib.sha256()
    for fam in ("random", "swap"):
        for na in (3, 4, 6):
            spec = base.replace(agents=na)
            for seed in range(20):
                d = generate(fam, seed, spec).to_dict()
                for extra in ("intruder", "track"):
                    d["generator"].pop(extra)
                assert d.pop("obstacle_prediction") == "velocity"
                h.update(json.dumps(d, sort_keys=True).encode())
    assert h.hexdigest() == PINNED_RANDOM_SWAP


@pytest.mark.parametrize("family", ["intruder", "track"])
def test_deterministic_and_seeded(base, family):
    spec = base.replace(agents=4)
    a = [generate(family, s, spec).to_dict() for s in range(6)]
    assert a == [generate(family, s, spec).to_dict() for s in range(6)]
    assert len({json.dumps(d, sort_keys=True) for d in a}) == 6  # seeds differ
    # Their own stream: not the random family's layout.
    rnd = generate("random", 0, spec)
    assert generate(family, 0, spec).start != rnd.start


def _crosses(a, b, c, v, t1) -> bool:
    """Whether the centre path c + v t, t in [0, t1], crosses the segment a-b (horizontal)."""
    p0, p1 = np.asarray(c[:2]), np.asarray(c[:2]) + t1 * np.asarray(v)
    a, b = np.asarray(a[:2]), np.asarray(b[:2])

    def orient(o, e, r):
        return np.sign((e[0] - o[0]) * (r[1] - o[1]) - (e[1] - o[1]) * (r[0] - o[0]))

    return orient(a, b, p0) != orient(a, b, p1) and orient(p0, p1, a) != orient(p0, p1, b)


@pytest.mark.parametrize("na", [1, 3, 4, 6])
def test_intruder_constraints(base, na):
    spec = base.replace(agents=na)
    rk = S.RandomFamilySpec()
    for seed in SEEDS:
        sc = generate("intruder", seed, spec)
        start, targets = sc.start, sc.references[0].positions
        assert len(start) == na and sc.references[0].at == 0 and not sc.trajectories
        assert 1 <= len(sc.obstacles) <= 2
        for c in sc.obstacles:
            speed = math.hypot(*c.velocity)
            assert 0.3 <= c.radius <= 0.6 and 0.5 <= speed <= 1.5 and c.height >= 6
            assert c.motion == "constant"
            # >= 2 m from every agent at t = 0 (surface to start, horizontally)
            for p in start:
                assert math.hypot(p[0] - c.center[0], p[1] - c.center[1]) - c.radius >= 2.0
            # crosses some agent's route during the flight
            assert any(
                _crosses(a, b, c.center, c.velocity, sc.duration)
                for a, b in zip(start, targets, strict=True)
            )
            # an escape exists: targets clear over the last 2 s ...
            for q in targets:
                d = (c.center[0] - q[0], c.center[1] - q[1])
                assert closest_approach(d, c.velocity, sc.duration - 2, sc.duration) >= (
                    c.radius + rk.clearance
                )
        # ... and two intruders never close the gap between them
        if len(sc.obstacles) == 2:
            c, o = sc.obstacles
            ts = np.linspace(0, sc.duration, 2001)
            gap = np.hypot(
                c.center[0] - o.center[0] + (c.velocity[0] - o.velocity[0]) * ts,
                c.center[1] - o.center[1] + (c.velocity[1] - o.velocity[1]) * ts,
            )
            assert gap.min() >= c.radius + o.radius + 2 * rk.spacing - 1e-9
        # starts and targets: the random family's spacing
        for pts in (start, targets):
            xy = np.asarray(pts)[:, :2]
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(na, 1)]
            assert d.size == 0 or d.min() >= rk.spacing
        assert f"intruder:{seed}:" in (sc.description or "")


def test_intruder_count_clipped_and_knobs(base):
    one = base.replace(agents=3, obstacles=S.ObstaclesSpec(capacity=1))
    assert all(len(generate("intruder", s, one).obstacles) == 1 for s in range(10))
    gen = S.GeneratorSpec(
        intruder=S.IntruderFamilySpec(cylinders=(2, 2), motion="random_turn", turn_rate=0.2)
    )
    spec = base.replace(agents=3, scenario=base.scenario.replace(generator=gen))
    sc = generate("intruder", 4, spec)
    assert len(sc.obstacles) == 2
    assert {(c.motion, c.turn_rate) for c in sc.obstacles} == {("random_turn", 0.2)}


@pytest.mark.parametrize("na", [1, 2, 4, 6])
def test_track_constraints(base, na):
    spec = base.replace(agents=na)
    k = S.TrackFamilySpec()
    kinds = set()
    for seed in SEEDS:
        sc = generate("track", seed, spec)
        assert len(sc.trajectories) == na and not sc.obstacles
        assert sc.references == (S.ReferenceChange(0.0, sc.start),)
        for tr, p in zip(sc.trajectories, sc.start, strict=True):
            kinds.add(tr.kind)
            assert tr.kind in ("circle", "figure_eight")
            assert 1.0 <= tr.radius <= 2.0 and 0.5 <= tr.speed <= 1.5
            assert tr.direction in (-1, 1)
            assert np.allclose(trajectory_point(tr, 0.0), p, atol=5e-4)  # starts at t = 0
        xy = np.asarray(sc.start)[:, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(na, 1)]
        assert d.size == 0 or d.min() >= k.spacing
        if na > 1:  # every path crosses another
            for i, tr in enumerate(sc.trajectories):
                assert any(
                    paths_cross(tr, o, spec.separation.half_height)
                    for j, o in enumerate(sc.trajectories)
                    if j != i
                )
        assert sc.duration <= 22
    if na >= 4:
        assert kinds == {"circle", "figure_eight"}


def test_trajectory_point_formulas():
    c = S.TrajectorySpec("circle", center=(1, 2, 1.5), radius=2, speed=1, phase=0.5)
    a = 0.5 + 1 / 2 * 3.0
    assert np.allclose(trajectory_point(c, 3.0), (1 + 2 * math.cos(a), 2 + 2 * math.sin(a), 1.5))
    e = S.TrajectorySpec("figure_eight", radius=1.5, speed=1.2, phase=0.1, direction=-1)
    a = 0.1 - 1.2 / 1.5 * 2.0
    assert np.allclose(
        trajectory_point(e, 2.0), (1.5 * math.sin(a), 1.5 * math.sin(a) * math.cos(a), 1.0)
    )
    far = S.TrajectorySpec("circle", center=(9, 0, 1), radius=1)
    assert not paths_cross(c, far, 1.0)
    assert not paths_cross(c, S.TrajectorySpec("circle", center=(1, 2, 3), radius=1.5), 1.0)


def test_crossing_share_is_inside_the_route():
    assert 0 < CROSSING_SHARE[0] < CROSSING_SHARE[1] < 1


def test_bad_knobs_name_the_key(base):
    bad = {
        "intruder": S.GeneratorSpec(intruder=S.IntruderFamilySpec(speed=(1.5, 0.5))),
        "track": S.GeneratorSpec(track=S.TrackFamilySpec(spacing=0.2)),
    }
    keys = {"intruder": "generator.intruder.speed", "track": "generator.track.spacing"}
    for fam, gen in bad.items():
        spec = base.replace(scenario=base.scenario.replace(generator=gen))
        with pytest.raises(ScenarioError) as exc:
            generate(fam, 0, spec)
        assert exc.value.key == keys[fam]
    with pytest.raises(ProblemFileError, match="generator.track.radius"):
        load_problem(PROBLEMS / "tracks.yaml", ["scenario.generator.track.radius=[2, 1]"])
    with pytest.raises(ProblemFileError, match="generated by scenario.generator"):
        load_problem(
            PROBLEMS / "tracks.yaml",
            [
                "scenario.trajectories=[{kind: circle, radius: 1.0}, {kind: circle}, "
                "{kind: circle}, {kind: circle}]"
            ],
        )


def test_shipped_problems_load():
    intr = load_problem(PROBLEMS / "intruders.yaml")
    assert intr.obstacles.capacity == 2 and intr.agents == 4 and not intr.reference.trajectory
    assert intr.scenario.generator.family == "intruder"
    assert any(c.moving for c in intr.scenario.obstacles)
    tr = load_problem(PROBLEMS / "tracks.yaml")
    assert tr.reference.kind == "trajectory" and tr.agents == 4
    assert len(tr.scenario.trajectories) == 4
    assert tr.scenario.to_dict() == generate("track", 0, tr).to_dict()
    random = load_problem(PROBLEMS / "random.yaml")
    for spec in (intr, tr):  # the solver settings are random.yaml's
        assert spec.solver == random.solver and spec.separation == random.separation
    # --scenario FAMILY:SEED and --set agents work as for the other families
    six = resolve_scenario("track:3", load_problem(PROBLEMS / "tracks.yaml", ["agents=6"]))
    assert len(six.scenario.trajectories) == 6
    other = resolve_scenario("intruder:5", tr, PROBLEMS / "tracks.yaml")
    assert other.scenario.obstacles and not other.scenario.trajectories
