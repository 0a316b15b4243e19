"""Scenario families: deterministic generated scenarios, and ``--scenario NAME|FILE|FAMILY:SEED``.

Four families, each a function of its layout seed and its knobs (``scenario.generator`` in
the problem file, docs/simulation.md#scenario-families):

- ``random:SEED``: starts and targets drawn in an area at altitudes in a band, with a few
  vertical cylinders; every start and target at least ``spacing`` from the others (horizontally)
  and ``clearance`` from every cylinder.
- ``swap:SEED``: agents evenly spaced on a circle, each flying to its antipode through the
  centre, on two flight levels about ``separation.half_height`` apart: agents on one level meet
  head-on, agents on different levels pass one above the other at the edge of the separation
  cylinder; optionally a cylinder off the centre.
- ``intruder:SEED`` and ``track:SEED`` (:mod:`codegen.spec.world_families`): the random
  family's starts and targets with moving cylinders crossing the routes; every agent on a
  circle or figure-eight, the paths crossing.

The layout seed only picks the layout; the plant noise keeps its own seed (``scenario.seed``).
The generators use :class:`random.Random` (whose stream Python keeps stable across versions)
and round every coordinate to the millimetre *before* checking the constraints, so the same
seed gives the same bytes everywhere and the rounded values meet the constraints exactly.

The loader calls :func:`layout` whenever ``scenario.generator.family`` is set, so a loaded
spec always holds a concrete scenario that ``codegen.sim.loop`` flies unchanged.
"""

from __future__ import annotations

import math
import re
from typing import Any

from codegen.errors import ScenarioError
from codegen.spec import SHIPPED_PROBLEMS
from codegen.spec.models import (
    Cylinder,
    GeneratorSpec,
    ObstaclesSpec,
    ProblemSpec,
    RandomFamilySpec,
    ReferenceChange,
    ScenarioSpec,
    SeparationSpec,
    SwapFamilySpec,
    Vec3,
)
from codegen.spec.scenario_tools import RESTARTS as _RESTARTS
from codegen.spec.scenario_tools import TRIES as _TRIES
from codegen.spec.scenario_tools import Layout, knob_issues
from codegen.spec.scenario_tools import Rng as _Rng
from codegen.spec.scenario_tools import apart as _apart
from codegen.spec.scenario_tools import area_capacity as _area_capacity
from codegen.spec.scenario_tools import check_knobs as _check
from codegen.spec.scenario_tools import clear_of as _clear_of
from codegen.spec.scenario_tools import cylinder_count as _cylinder_count
from codegen.spec.scenario_tools import g as _g
from codegen.spec.scenario_tools import make_layout as _layout
from codegen.spec.scenario_tools import mm as _mm
from codegen.spec.scenario_tools import plural as _plural
from codegen.spec.scenario_tools import random_points as _random_points
from codegen.spec.world_families import intruder_layout, track_layout

__all__ = [
    "FAMILIES",
    "SHIPPED_SCENARIOS",
    "Layout",
    "ScenarioError",
    "generate",
    "knob_issues",
    "layout",
    "parse_family",
]

FAMILIES = ("random", "swap", "intruder", "track")
#: The shipped scenario files (``--scenario NAME``).
SHIPPED_SCENARIOS = SHIPPED_PROBLEMS / "scenarios"


# --------------------------------------------------------------------------- random


def _random_layout(
    seed: int, k: RandomFamilySpec, agents: int, sep: SeparationSpec, obs: ObstaclesSpec
) -> Layout:
    _check("random", k, sep, obs)
    rng = _Rng("random", seed)
    (x0, x1), (y0, y1), (a0, a1) = k.x, k.y, k.altitude
    s = k.spacing
    most = _area_capacity(k)
    area = f"x [{_g(x0)}, {_g(x1)}] m, y [{_g(y0)}, {_g(y1)}] m"
    if agents > most:
        raise ScenarioError(
            "generator.random",
            f"{agents} agents at least {_g(s)} m apart "
            f"(spacing) do not fit in {area}: it holds at most {most}; enlarge "
            "x / y or lower spacing",
        )
    z_mid = _mm((a0 + a1) / 2)

    def cylinder(cyls: list[Cylinder]) -> Cylinder | None:
        for _ in range(_TRIES):
            r = _mm(rng.uniform(*k.cylinder_radius))
            c = Cylinder(
                (_mm(rng.uniform(x0, x1)), _mm(rng.uniform(y0, y1)), z_mid),
                r,
                _mm(rng.uniform(*k.cylinder_height)),
            )
            if all(
                math.hypot(c.center[0] - o.center[0], c.center[1] - o.center[1])
                >= c.radius + o.radius + s
                for o in cyls
            ):
                return c
        return None

    for _ in range(_RESTARTS):
        n_cyl = _cylinder_count(rng, k.cylinders, obs.capacity)
        cyls: list[Cylinder] = []
        while len(cyls) < n_cyl and (c := cylinder(cyls)) is not None:
            cyls.append(c)
        if len(cyls) < n_cyl:
            continue
        points = _random_points(rng, k, agents, cyls)
        if points is not None:
            start, targets = points
            leg = max(math.dist(a, b) for a, b in zip(start, targets, strict=True))
            what = (
                f"random:{seed}: {_plural(agents, 'agent')} between random points in "
                f"{area}, z [{_g(a0)}, {_g(a1)}] m, at least {_g(s)} m apart"
            )
            return _layout(start, targets, cyls, k.duration, leg, what, f"longest leg {leg:.1f} m")
    raise ScenarioError(
        "generator.random",
        f"could not place {_plural(agents, 'agent')} at "
        f"least {_g(s)} m apart and {_g(k.clearance)} m clear of "
        f"{_plural(n_cyl, 'cylinder')} in {area} (layout seed {seed}); enlarge "
        "x / y or lower spacing, clearance or cylinders",
    )


# --------------------------------------------------------------------------- swap


def _swap_layout(
    seed: int, k: SwapFamilySpec, agents: int, sep: SeparationSpec, obs: ObstaclesSpec
) -> Layout:
    _check("swap", k, sep, obs)
    rng = _Rng("swap", seed)
    gap = sep.half_height if k.level_gap is None else k.level_gap
    a0, a1 = k.altitude
    if a1 - a0 < gap + k.level_jitter:
        raise ScenarioError(
            "generator.swap.altitude",
            f"the band [{_g(a0)}, {_g(a1)}] m is "
            f"narrower than level_gap + level_jitter = {_g(gap + k.level_jitter)}"
            " m, so the two levels do not fit in it",
        )
    radius, ring = _swap_ring(rng, k, agents)
    dz = _mm(gap + rng.uniform(-k.level_jitter, k.level_jitter))
    low = _mm(rng.uniform(a0, a1 - dz))
    high = _mm(low + dz)
    n_high = agents // 2 + (agents % 2 if rng.coin() else 0)
    levels = rng.shuffled([high] * n_high + [low] * (agents - n_high))
    start = tuple((x, y, z) for (x, y), z in zip(ring, levels, strict=True))
    targets = tuple((_mm(-x), _mm(-y), z) for x, y, z in start)
    cyls = _swap_cylinders(rng, k, obs.capacity, radius, start + targets, seed)
    what = (
        f"swap:{seed}: {_plural(agents, 'agent')} fly to their antipodes across a circle of "
        f"radius {_g(radius)} m on two levels, z {_g(low)} m ({agents - n_high}) and "
        f"{_g(high)} m ({n_high}), dz {_g(dz)} m"
    )
    return _layout(start, targets, cyls, k.duration, 2 * radius, what)


def _swap_ring(
    rng: _Rng, k: SwapFamilySpec, agents: int
) -> tuple[float, list[tuple[float, float]]]:
    """The circle radius and the agents' (x, y) on it, evenly spread from a random angle and
    at least ``k.spacing`` apart."""
    need = k.spacing / (2 * math.sin(math.pi / agents)) if agents > 1 else 0.0
    r_lo, r_hi = max(k.radius[0], need), k.radius[1]
    if r_lo > r_hi:
        raise ScenarioError(
            "generator.swap.radius",
            f"{agents} agents at least {_g(k.spacing)} "
            f"m apart (spacing) need a circle radius of at least {need:.3f} m, "
            f"got at most {_g(r_hi)} m",
        )
    step = 2 * math.pi / agents
    for _ in range(_TRIES):
        radius = _mm(rng.uniform(r_lo, r_hi))
        theta0 = rng.uniform(0.0, step)
        ring = [
            (_mm(radius * math.cos(theta0 + i * step)), _mm(radius * math.sin(theta0 + i * step)))
            for i in range(agents)
        ]
        if all(_apart(p, ring[:i], k.spacing) for i, p in enumerate(ring)):
            return radius, ring
    raise ScenarioError(
        "generator.swap.radius",
        f"could not space {agents} agents "
        f"{_g(k.spacing)} m apart on a circle of radius {_g(r_lo)} to "
        f"{_g(r_hi)} m; widen radius",
    )


def _swap_cylinders(
    rng: _Rng,
    k: SwapFamilySpec,
    capacity: int,
    radius: float,
    points: tuple[Vec3, ...],
    seed: int,
) -> list[Cylinder]:
    """Cylinders between the centre and the circle, ``k.clearance`` clear of the centre and of
    every start and target, ``k.spacing`` apart from each other."""
    n_cyl = _cylinder_count(rng, k.cylinders, capacity)
    cyls: list[Cylinder] = []
    z_mid = _mm((k.altitude[0] + k.altitude[1]) / 2)
    for _ in range(_TRIES * max(n_cyl, 1)):
        if len(cyls) == n_cyl:
            break
        r = _mm(rng.uniform(*k.cylinder_radius))
        dist, angle = rng.uniform(*k.cylinder_offset) * radius, rng.uniform(0.0, 2 * math.pi)
        c = Cylinder(
            (_mm(dist * math.cos(angle)), _mm(dist * math.sin(angle)), z_mid),
            r,
            _mm(rng.uniform(*k.cylinder_height)),
        )
        if (
            _clear_of((0.0, 0.0), [c], k.clearance)
            and all(_clear_of(p, [c], k.clearance) for p in points)
            and all(
                math.hypot(c.center[0] - o.center[0], c.center[1] - o.center[1])
                >= r + o.radius + k.spacing
                for o in cyls
            )
        ):
            cyls.append(c)
    if len(cyls) < n_cyl:
        raise ScenarioError(
            "generator.swap.cylinders",
            f"could not fit "
            f"{_plural(n_cyl, 'cylinder')} (radius {_g(k.cylinder_radius[0])} to"
            f" {_g(k.cylinder_radius[1])} m) between the centre and the circle "
            f"(radius {_g(radius)} m) {_g(k.clearance)} m clear of both (layout "
            f"seed {seed}); lower cylinder_radius or clearance, or widen "
            "cylinder_offset or radius",
        )
    return cyls


_LAYOUTS: dict[str, Any] = {
    "random": lambda gen, *a: _random_layout(gen.seed, gen.random, *a),
    "swap": lambda gen, *a: _swap_layout(gen.seed, gen.swap, *a),
    "intruder": lambda gen, *a: intruder_layout(gen.seed, gen.intruder, gen.random, *a),
    "track": lambda gen, *a: track_layout(gen.seed, gen.track, *a),
}


# --------------------------------------------------------------------------- public API


def layout(
    gen: GeneratorSpec, agents: int, separation: SeparationSpec, obstacles: ObstaclesSpec
) -> Layout:
    """The layout of ``gen.family`` with ``gen.seed`` and its knobs (raises ScenarioError)."""
    if gen.family not in _LAYOUTS:
        raise ScenarioError(
            "generator.family",
            f"unknown family {gen.family!r} (known families: {', '.join(FAMILIES)})",
        )
    if agents < 1:
        raise ScenarioError("generator", f"needs at least one agent, got {agents}")
    return _LAYOUTS[gen.family](gen, agents, separation, obstacles)


def generate(family: str, seed: int, spec: ProblemSpec) -> ScenarioSpec:
    """The ``family:seed`` scenario for ``spec``: its agents, obstacle capacity and separation,
    the knobs of ``spec.scenario.generator`` (defaults if none), and the noise, noise seed and
    outer iterations of ``spec.scenario``. Raises ScenarioError naming the knob to change."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(
            "generator.seed", f"the layout seed must be an integer >= 0, got {seed!r}"
        )
    base = spec.scenario
    knobs = base.generator if base is not None and base.generator is not None else GeneratorSpec()
    gen = GeneratorSpec(family, seed, knobs.random, knobs.swap, knobs.intruder, knobs.track)
    lay = layout(gen, spec.agents, spec.separation, spec.obstacles)
    kept: dict[str, Any] = (
        {}
        if base is None
        else {"seed": base.seed, "noise": base.noise, "outer_iterations": base.outer_iterations}
    )
    return ScenarioSpec(
        duration=lay.duration,
        start=lay.start,
        references=(ReferenceChange(0.0, lay.targets),),
        obstacles=lay.cylinders,
        generator=gen,
        description=lay.description,
        trajectories=lay.trajectories,
        **kept,
    )


def parse_family(name: str) -> tuple[str, int] | None:
    """``"random:17"`` -> ("random", 17); None when ``name`` is not FAMILY:SEED-shaped.

    Raises ScenarioError for an unknown family or a bad seed."""
    m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_-]*):(.*)", name.strip())
    if m is None:
        return None
    family, seed = m[1], m[2].strip()
    if family not in FAMILIES:
        import difflib

        close = difflib.get_close_matches(family, FAMILIES, n=1, cutoff=0.5)
        hint = f"; did you mean '{close[0]}:{seed}'?" if close else ""
        raise ScenarioError(
            "generator.family",
            f"unknown scenario family '{family}'{hint} "
            f"(known families: {', '.join(f + ':SEED' for f in FAMILIES)})",
        )
    if not re.fullmatch(r"\d+", seed):
        raise ScenarioError(
            "generator.seed",
            f"the layout seed of '{name}' must be an integer >= 0, got '{seed}' (e.g. {family}:0)",
        )
    return family, int(seed)
