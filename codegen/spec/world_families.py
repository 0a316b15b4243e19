"""The scenario families of a changing world (docs/simulation.md#scenario-families).

- ``intruder:SEED``: the random family's starts and targets (its area, band, spacing and
  clearance, drawn from the intruder family's own stream) and one or two tall cylinders
  moving at constant velocity across the agents' routes. Each crosses one agent's
  start-target segment at 25-75 % of it, about when that agent gets there, at 45-135 degrees
  to it; its surface starts at least ``start_distance`` from every start; an escape exists:
  two intruders' surfaces stay at least twice the random ``spacing`` apart for the whole
  flight (no agent is squeezed between them) and every target is at least the random
  ``clearance`` from every surface over the last 2 s (the swarm can settle). The checks use
  the nominal constant-velocity paths (``motion: random_turn`` wanders off them).
- ``track:SEED``: every agent on a circle or a figure-eight (TrajectorySpec) about a centre
  drawn in an area, of radius and speed drawn from their ranges, from a random phase in a
  random direction; it starts at rest at its trajectory's t = 0 point, the starts at least
  ``spacing`` apart, and every agent's path crosses another's within the separation
  half-height (at two agents and more). The one reference is the start: the loop sends each
  step's trajectory window.

Like :mod:`codegen.spec.scenarios`, every coordinate and velocity is rounded to the
millimetre (per second) before the constraints are checked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from codegen.errors import ScenarioError
from codegen.spec.models import (
    Cylinder,
    IntruderFamilySpec,
    ObstaclesSpec,
    Positions,
    RandomFamilySpec,
    SeparationSpec,
    TrackFamilySpec,
    TrajectorySpec,
    Vec3,
)
from codegen.spec.scenario_tools import (
    RESTARTS,
    TRIES,
    Layout,
    Rng,
    apart,
    area_capacity,
    auto_duration,
    check_knobs,
    cylinder_count,
    g,
    knob_issues,
    mm,
    plural,
    radii_text,
    random_points,
)

__all__ = [
    "CROSSING_ANGLE",
    "CROSSING_SHARE",
    "SETTLE_WINDOW_S",
    "closest_approach",
    "intruder_layout",
    "path_points",
    "paths_cross",
    "track_layout",
    "trajectory_point",
]

#: Where an intruder crosses its agent's route: this share range of the start-target leg.
CROSSING_SHARE = (0.25, 0.75)
#: The intruder's heading against the route, either side: radians.
CROSSING_ANGLE = (math.pi / 4, 3 * math.pi / 4)
#: Targets are clear of every intruder over this last part of the flight, s.
SETTLE_WINDOW_S = 2.0
_LAP_CAP_S, _TRACK_SETTLE_S = 20.0, 2.0  # track's automatic duration: 2 s + lap (<= 20 s)
_PATH_POINTS = 240  # polyline points per closed path for the crossing test


def _ranges_ok(family: str, knobs: object) -> None:
    for key, msg in knob_issues(family, knobs.to_dict()):  # type: ignore[attr-defined]
        raise ScenarioError(f"generator.{family}.{key}", msg)


def closest_approach(p: Sequence[float], v: Sequence[float], t0: float, t1: float) -> float:
    """min over t in [t0, t1] of |p + v t| (horizontal: the first two components)."""
    vv = v[0] * v[0] + v[1] * v[1]
    t = t0 if vv == 0 else min(max(-(p[0] * v[0] + p[1] * v[1]) / vv, t0), t1)
    return math.hypot(p[0] + v[0] * t, p[1] + v[1] * t)


# --------------------------------------------------------------------------- intruder


def _intruder(
    rng: Rng,
    k: IntruderFamilySpec,
    rk: RandomFamilySpec,
    start: Positions,
    targets: Positions,
    placed: list[Cylinder],
    duration: float,
) -> Cylinder | None:
    """One intruder crossing a random agent's route (see the module docstring), or None."""
    z_mid = mm((rk.altitude[0] + rk.altitude[1]) / 2)
    for _ in range(TRIES):
        i = rng.integer(0, len(start) - 1)
        (ax, ay, _az), (bx, by, _bz) = start[i], targets[i]
        leg = math.hypot(bx - ax, by - ay)
        f = rng.uniform(*CROSSING_SHARE)
        r = mm(rng.uniform(*k.cylinder_radius))
        height = mm(rng.uniform(*k.cylinder_height))
        speed = rng.uniform(*k.speed)
        side = 1.0 if rng.coin() else -1.0
        heading = math.atan2(by - ay, bx - ax) + side * rng.uniform(*CROSSING_ANGLE)
        t_cross = 1.0 + f * leg * rng.uniform(0.7, 1.3)  # about when agent i gets there
        v = (mm(speed * math.cos(heading)), mm(speed * math.sin(heading)))
        px, py = ax + f * (bx - ax), ay + f * (by - ay)
        c = Cylinder(
            (mm(px - v[0] * t_cross), mm(py - v[1] * t_cross), z_mid),
            r,
            height,
            velocity=v,
            motion=k.motion,
            turn_rate=k.turn_rate,
        )
        if leg >= 2 * rk.spacing and _intruder_ok(c, k, rk, start, targets, placed, duration):
            return c
    return None


def _intruder_ok(
    c: Cylinder,
    k: IntruderFamilySpec,
    rk: RandomFamilySpec,
    start: Positions,
    targets: Positions,
    placed: list[Cylinder],
    duration: float,
) -> bool:
    """The rounded intruder meets the family's constraints (module docstring)."""
    (ox, oy, _), (vx, vy) = c.center, c.velocity
    speed = math.hypot(vx, vy)
    if not k.speed[0] <= speed <= k.speed[1]:
        return False
    if any(math.hypot(s[0] - ox, s[1] - oy) - c.radius < k.start_distance for s in start):
        return False
    t0 = max(duration - SETTLE_WINDOW_S, 0.0)
    for q in targets:
        if closest_approach((ox - q[0], oy - q[1]), (vx, vy), t0, duration) < c.radius + (
            rk.clearance
        ):
            return False
    for o in placed:
        d = (ox - o.center[0], oy - o.center[1])
        dv = (vx - o.velocity[0], vy - o.velocity[1])
        if closest_approach(d, dv, 0.0, duration) < c.radius + o.radius + 2 * rk.spacing:
            return False
    return True


def intruder_layout(
    seed: int,
    k: IntruderFamilySpec,
    rk: RandomFamilySpec,
    agents: int,
    sep: SeparationSpec,
    obs: ObstaclesSpec,
) -> Layout:
    """The ``intruder:SEED`` layout (module docstring); raises ScenarioError naming the knob."""
    check_knobs("random", rk, sep, obs)
    _ranges_ok("intruder", k)
    most = area_capacity(rk)
    area = f"x [{g(rk.x[0])}, {g(rk.x[1])}] m, y [{g(rk.y[0])}, {g(rk.y[1])}] m"
    if agents > most:
        raise ScenarioError(
            "generator.random",
            f"{agents} agents at least {g(rk.spacing)} m apart (spacing) do not fit in "
            f"{area}: it holds at most {most}; enlarge x / y or lower spacing",
        )
    rng = Rng("intruder", seed)
    n_cyl = 0
    for _ in range(RESTARTS):
        n_cyl = cylinder_count(rng, k.cylinders, obs.capacity)
        points = random_points(rng, rk, agents, [])
        if points is None:
            continue
        start, targets = points
        leg = max(math.dist(a, b) for a, b in zip(start, targets, strict=True))
        duration = auto_duration(k.duration, leg)
        cyls: list[Cylinder] = []
        while (
            len(cyls) < n_cyl
            and (c := _intruder(rng, k, rk, start, targets, cyls, duration)) is not None
        ):
            cyls.append(c)
        if len(cyls) < n_cyl:
            continue
        speeds = ", ".join(g(mm(math.hypot(*c.velocity))) for c in cyls)
        text = "; ".join(
            [
                f"intruder:{seed}: {plural(agents, 'agent')} between random points in {area}, "
                f"z [{g(rk.altitude[0])}, {g(rk.altitude[1])}] m, at least {g(rk.spacing)} "
                "m apart",
                radii_text(cyls).replace("cylinder", "moving cylinder", 1)
                + (f" at {speeds} m/s ({k.motion})" if cyls else ""),
                f"longest leg {leg:.1f} m",
                f"{g(duration)} s",
            ]
        )
        return Layout(start, targets, tuple(cyls), duration, text)
    raise ScenarioError(
        "generator.intruder",
        f"could not place {plural(n_cyl, 'intruder')} crossing the routes of "
        f"{plural(agents, 'agent')} in {area} at least {g(k.start_distance)} m from every "
        f"start (layout seed {seed}); enlarge x / y, or lower start_distance, cylinders or "
        "cylinder_radius",
    )


# --------------------------------------------------------------------------- track


def trajectory_point(traj: TrajectorySpec, t: float) -> Vec3:
    """Position of a circle or figure-eight trajectory at time t (TrajectorySpec's formulas:
    angle a = phase + direction * speed / radius * t; circle: centre + radius (cos a, sin a);
    figure-eight: centre + radius (sin a, sin a cos a); at the centre's height)."""
    a = traj.phase + traj.direction * traj.speed / traj.radius * t
    cx, cy, cz = traj.center
    if traj.kind == "circle":
        return (cx + traj.radius * math.cos(a), cy + traj.radius * math.sin(a), cz)
    if traj.kind == "figure_eight":
        return (cx + traj.radius * math.sin(a), cy + traj.radius * math.sin(a) * math.cos(a), cz)
    raise ValueError(f"trajectory_point: kind {traj.kind!r} is neither circle nor figure_eight")


def path_points(traj: TrajectorySpec, n: int = _PATH_POINTS) -> list[tuple[float, float]]:
    """The closed path of a circle or figure-eight as n + 1 (x, y) points (one period)."""
    lap = 2 * math.pi * traj.radius / traj.speed if traj.speed > 0 else 0.0
    return [trajectory_point(traj, lap * j / n)[:2] for j in range(n + 1)]


def paths_cross(p: TrajectorySpec, q: TrajectorySpec, half_height: float) -> bool:
    """Whether the horizontal paths of p and q intersect (as polylines of
    :func:`path_points`), their heights within half_height."""
    if abs(p.center[2] - q.center[2]) >= half_height:
        return False
    pp, qq = np.asarray(path_points(p)), np.asarray(path_points(q))
    a, b = pp[:-1, None, :], pp[1:, None, :]  # (n, 1, 2): p's segments
    c, d = qq[None, :-1, :], qq[None, 1:, :]  # (1, m, 2): q's segments

    def orient(o: np.ndarray, e: np.ndarray, r: np.ndarray) -> np.ndarray:
        return (e[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (e[..., 1] - o[..., 1]) * (
            r[..., 0] - o[..., 0]
        ) > 0

    hit = (orient(a, b, c) != orient(a, b, d)) & (orient(c, d, a) != orient(c, d, b))
    return bool(hit.any())


def _span(values: Sequence[float]) -> str:
    lo, hi = min(values), max(values)
    return g(lo) if lo == hi else f"{g(lo)}-{g(hi)}"


def _track(rng: Rng, k: TrackFamilySpec) -> TrajectorySpec:
    kind = "figure_eight" if rng.uniform(0.0, 1.0) < k.figure_eight else "circle"
    center = (mm(rng.uniform(*k.x)), mm(rng.uniform(*k.y)), mm(rng.uniform(*k.altitude)))
    return TrajectorySpec(
        kind,
        center=center,
        radius=mm(rng.uniform(*k.radius)),
        speed=mm(rng.uniform(*k.speed)),
        phase=mm(rng.uniform(0.0, 2 * math.pi)),
        direction=1 if rng.coin() else -1,
    )


def _crossing(trajs: Sequence[TrajectorySpec], half_height: float) -> bool:
    """Every path crosses at least one other (trivially true for a single agent)."""
    if len(trajs) < 2:
        return True
    crossed = [False] * len(trajs)
    for i in range(len(trajs)):
        for j in range(i + 1, len(trajs)):
            if (not crossed[i] or not crossed[j]) and paths_cross(trajs[i], trajs[j], half_height):
                crossed[i] = crossed[j] = True
    return all(crossed)


def track_layout(
    seed: int, k: TrackFamilySpec, agents: int, sep: SeparationSpec, obs: ObstaclesSpec
) -> Layout:
    """The ``track:SEED`` layout (module docstring); raises ScenarioError naming the knob."""
    check_knobs("track", k, sep, obs)
    if k.speed[0] <= 0:
        raise ScenarioError("generator.track.speed", f"must be > 0, got min {g(k.speed[0])}")
    rng = Rng("track", seed)
    for _ in range(RESTARTS):
        trajs: list[TrajectorySpec] = []
        starts: list[Vec3] = []
        for _i in range(agents):
            for _try in range(TRIES):
                traj = _track(rng, k)
                p = tuple(mm(v) for v in trajectory_point(traj, 0.0))
                if apart(p, starts, k.spacing):
                    trajs.append(traj)
                    starts.append(p)  # type: ignore[arg-type]
                    break
            else:
                break
        if len(trajs) == agents and _crossing(trajs, sep.half_height):
            lap = max(2 * math.pi * t.radius / t.speed for t in trajs)
            duration = (
                float(k.duration)
                if k.duration is not None
                else math.ceil((_TRACK_SETTLE_S + min(lap, _LAP_CAP_S)) * 2.0) / 2.0
            )
            eights = sum(t.kind == "figure_eight" for t in trajs)
            text = "; ".join(
                [
                    f"track:{seed}: {plural(agents, 'agent')} on "
                    f"{plural(agents - eights, 'circle')} and {plural(eights, 'figure-eight')}"
                    + (", the paths crossing" if agents > 1 else ""),
                    f"radius {_span([t.radius for t in trajs])} m, "
                    f"speed {_span([t.speed for t in trajs])} m/s",
                    f"{g(duration)} s",
                ]
            )
            start = tuple(starts)
            return Layout(start, start, (), duration, text, tuple(trajs))
    raise ScenarioError(
        "generator.track",
        f"could not place {plural(agents, 'agent')} on crossing circles and figure-eights "
        f"with starts at least {g(k.spacing)} m apart (layout seed {seed}); widen x / y or "
        "radius, or lower spacing",
    )
