"""What the scenario families share (:mod:`codegen.spec.scenarios`,
:mod:`codegen.spec.world_families`): the :class:`Layout` a family generates, the seeded
uniform draws, millimetre rounding, the horizontal distance tests and the knob checks.

Every draw goes through :class:`Rng`, which uses :meth:`random.Random.random` only (a stream
Python keeps stable across versions), so the same family and seed give the same bytes
everywhere.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from codegen.errors import ScenarioError
from codegen.spec.models import (
    Cylinder,
    ObstaclesSpec,
    Positions,
    RandomFamilySpec,
    SeparationSpec,
    TrajectorySpec,
    Vec3,
)

TRIES = 400  # draws per point or cylinder before a layout attempt is abandoned
RESTARTS = 25  # layout attempts before giving up
SETTLE_S, S_PER_M = 6.0, 1.0  # automatic duration: 6 s + 1 s per metre of the longest leg
#: The [min, max] knobs of each family (checked ordered).
RANGES = {
    "random": ("x", "y", "altitude", "cylinders", "cylinder_radius", "cylinder_height"),
    "swap": (
        "radius",
        "altitude",
        "cylinders",
        "cylinder_radius",
        "cylinder_height",
        "cylinder_offset",
    ),
    "intruder": ("cylinders", "cylinder_radius", "cylinder_height", "speed"),
    "track": ("x", "y", "altitude", "radius", "speed"),
}


@dataclass(frozen=True)
class Layout:
    """What a family generates: the rest of the scenario comes from the problem."""

    start: Positions
    targets: Positions  # the one reference, from t = 0
    cylinders: tuple[Cylinder, ...]
    duration: float
    description: str
    trajectories: tuple[TrajectorySpec, ...] = ()  # none, or one per agent


class Rng:
    """Uniform draws from random.Random's stable ``random()`` only (no version-dependent calls)."""

    def __init__(self, family: str, seed: int):
        self._r = random.Random(f"cnmpc-gen/{family}:{seed}")

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self._r.random()

    def integer(self, lo: int, hi: int) -> int:
        """Uniform in lo..hi inclusive."""
        return min(hi, lo + int(self._r.random() * (hi - lo + 1)))

    def coin(self) -> bool:
        return self.integer(0, 1) == 1

    def shuffled(self, items: Sequence[Any]) -> list[Any]:
        out = list(items)
        for i in range(len(out) - 1, 0, -1):  # Fisher-Yates
            j = self.integer(0, i)
            out[i], out[j] = out[j], out[i]
        return out


def mm(v: float) -> float:
    """Rounded to the millimetre (and -0.0 made 0.0)."""
    return round(v, 3) + 0.0


def g(v: float) -> str:
    return f"{v:g}"


def auto_duration(knob: float | None, leg: float) -> float:
    """The knob, or 6 s + 1 s per metre of ``leg`` rounded up to 0.5 s."""
    if knob is not None:
        return float(knob)
    return math.ceil((SETTLE_S + S_PER_M * leg) * 2.0) / 2.0


def clear_of(p: Sequence[float], cylinders: Sequence[Cylinder], clearance: float) -> bool:
    return all(
        math.hypot(p[0] - c.center[0], p[1] - c.center[1]) >= c.radius + clearance
        for c in cylinders
    )


def apart(p: Sequence[float], others: Sequence[Sequence[float]], spacing: float) -> bool:
    return all(math.hypot(p[0] - q[0], p[1] - q[1]) >= spacing for q in others)


def cylinder_count(rng: Rng, counts: Sequence[int], capacity: int) -> int:
    lo, hi = min(counts[0], capacity), min(counts[1], capacity)
    return rng.integer(lo, hi)


def plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def radii_text(cylinders: Sequence[Cylinder]) -> str:
    if not cylinders:
        return "no cylinders"
    radii = ", ".join(g(c.radius) for c in cylinders)
    return f"{plural(len(cylinders), 'cylinder')} (r {radii} m)"


def make_layout(
    start: Positions,
    targets: Positions,
    cylinders: Sequence[Cylinder],
    duration: float | None,
    leg: float,
    what: str,
    *notes: str,
) -> Layout:
    """The layout, its duration the knob's or enough for the longest ``leg``; its description
    says what it is, its cylinders, the ``notes`` and the duration."""
    seconds = auto_duration(duration, leg)
    text = "; ".join([what, radii_text(cylinders), *notes, f"{g(seconds)} s"])
    return Layout(start, targets, tuple(cylinders), seconds, text)


def knob_issues(family: str, knobs: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Problems of a family's knobs alone, as (knob name, message): every [min, max] ordered."""
    out = []
    for key in RANGES[family]:
        v = knobs.get(key)
        if v is not None and v[0] > v[1]:
            out.append((key, f"must be [min, max] with min <= max, got [{g(v[0])}, {g(v[1])}]"))
    return out


def check_knobs(family: str, knobs: Any, sep: SeparationSpec, obs: ObstaclesSpec) -> None:
    """Raise ScenarioError for knobs that cannot work with this problem: an unordered range,
    a ``spacing`` below the separation planning radius, a ``clearance`` (if the family has
    one) below the obstacle margin."""
    where = f"generator.{family}"
    for key, msg in knob_issues(family, knobs.to_dict()):
        raise ScenarioError(f"{where}.{key}", msg)
    if knobs.spacing < sep.planning_radius:
        raise ScenarioError(
            f"{where}.spacing",
            f"{g(knobs.spacing)} m is below the separation "
            f"planning radius {g(sep.planning_radius)} m (separation.r_safety "
            "+ separation.margin): agents would start in violation",
        )
    clearance = getattr(knobs, "clearance", None)
    if clearance is not None and clearance < obs.margin:
        raise ScenarioError(
            f"{where}.clearance",
            f"{g(clearance)} m is below "
            f"obstacles.margin {g(obs.margin)} m: agents would start inside "
            "a planned cylinder",
        )


def random_point(
    rng: Rng, k: RandomFamilySpec, placed: list[Vec3], cyls: list[Cylinder]
) -> Vec3 | None:
    """A point of the random family's area and band, ``k.spacing`` from ``placed`` and
    ``k.clearance`` from ``cyls`` (None after TRIES draws)."""
    (x0, x1), (y0, y1), (a0, a1) = k.x, k.y, k.altitude
    for _ in range(TRIES):
        p = (mm(rng.uniform(x0, x1)), mm(rng.uniform(y0, y1)), mm(rng.uniform(a0, a1)))
        if apart(p, placed, k.spacing) and clear_of(p, cyls, k.clearance):
            return p
    return None


def random_points(
    rng: Rng, k: RandomFamilySpec, agents: int, cyls: list[Cylinder]
) -> tuple[Positions, Positions] | None:
    """The random family's starts and targets (each set ``k.spacing`` apart, ``k.clearance``
    from ``cyls``), or None when a set cannot be placed."""
    sets: list[list[Vec3]] = []
    for _set in ("start", "target"):
        placed: list[Vec3] = []
        while len(placed) < agents and (p := random_point(rng, k, placed, cyls)) is not None:
            placed.append(p)
        if len(placed) < agents:
            return None
        sets.append(placed)
    return tuple(sets[0]), tuple(sets[1])


def area_capacity(k: RandomFamilySpec) -> int:
    """How many points ``k.spacing`` apart the random family's area can hold at most: discs
    of radius s/2 around them are disjoint and lie in the area grown by s/2 (hexagonal
    packing bound)."""
    (x0, x1), (y0, y1), s = k.x, k.y, k.spacing
    return math.floor((x1 - x0 + s) * (y1 - y0 + s) / (s * s * math.sqrt(3) / 2))


__all__ = [
    "RANGES",
    "RESTARTS",
    "TRIES",
    "Layout",
    "Rng",
    "ScenarioError",
    "apart",
    "area_capacity",
    "auto_duration",
    "check_knobs",
    "clear_of",
    "cylinder_count",
    "g",
    "knob_issues",
    "make_layout",
    "mm",
    "plural",
    "radii_text",
    "random_point",
    "random_points",
]
