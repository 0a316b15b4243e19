"""The world a swarm flies in, apart from the vehicles: moving obstacles, reference
trajectories and the events that take agents out of the swarm and put them back.

- :class:`ObstacleWorld`: the obstacles' TRUE motion, one step of Ts at a time: ``constant``
  velocity, or ``random_turn`` (speed kept, heading a random walk of std
  ``turn_rate * sqrt(Ts)`` per step drawn from the obstacle's own stream
  ``numpy.random.default_rng([seed, 29, i])``, never the plant's noise).
- :func:`trajectory_state` / :func:`reference_window`: a :class:`TrajectorySpec`'s position and
  velocity at time t, and the (N+1, Na, 8) window of reference rows at t + j Ts.
- :class:`Roster`: the event schedule and who is active at step k; a join that would put the
  agent inside another active agent's separation cylinder or inside an obstacle is refused.

docs/simulation.md ("A changing world") describes what the loop does with them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from codegen.spec.layout import NX
from codegen.spec.models import Cylinder, EventSpec, SeparationSpec, TrajectorySpec

__all__ = [
    "ROW",
    "EventOutcome",
    "ObstacleWorld",
    "Roster",
    "event_step",
    "reference_window",
    "sent_rows",
    "trajectory_state",
    "trajectory_states",
]

#: Values of one obstacle row: ox, oy, oz, r, l, vx, vy.
ROW = 7
_STREAM = 29  # the issue number: the obstacles' random streams are [seed, 29, i]


# --------------------------------------------------------------------------- obstacles


class ObstacleWorld:
    """The true state of every obstacle: (M, 7) rows (ox, oy, oz, r, l, vx, vy) at the
    current step, advanced by :meth:`advance`."""

    def __init__(self, cylinders: Sequence[Cylinder], seed: int, ts: float):
        self.cylinders = tuple(cylinders)
        self.ts = float(ts)
        self._rows = np.array(
            [(*c.as_param(), *c.velocity) for c in self.cylinders], float
        ).reshape(-1, ROW)
        self._rngs = [np.random.default_rng([int(seed), _STREAM, i]) for i in range(len(cylinders))]

    @property
    def rows(self) -> np.ndarray:
        """A copy of the (M, 7) true rows now."""
        return self._rows.copy()

    @property
    def moving(self) -> bool:
        """Whether any obstacle moves."""
        return any(c.moving for c in self.cylinders)

    def advance(self) -> np.ndarray:
        """Move every obstacle by one step: centre += velocity Ts; a ``random_turn`` one then
        turns its velocity by a N(0, (turn_rate sqrt(Ts))^2) angle. Returns the new rows."""
        r = self._rows
        r[:, 0:2] += r[:, 5:7] * self.ts
        for i, c in enumerate(self.cylinders):
            if c.motion != "random_turn":
                continue
            turn = self._rngs[i].standard_normal() * c.turn_rate * math.sqrt(self.ts)
            cs, sn = math.cos(turn), math.sin(turn)
            vx, vy = r[i, 5], r[i, 6]
            r[i, 5], r[i, 6] = cs * vx - sn * vy, sn * vx + cs * vy
        return self.rows


def sent_rows(true_rows: np.ndarray, prediction: str) -> np.ndarray:
    """The obstacle rows the controller is sent: the true rows (``velocity``), or with their
    velocities zeroed (``still``: the controller predicts them standing)."""
    out = np.array(true_rows, float).reshape(-1, ROW)
    if prediction == "still":
        out[:, 5:7] = 0.0
    return out


# --------------------------------------------------------------------------- trajectories


def trajectory_state(tr: TrajectorySpec, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and velocity (3,) of trajectory ``tr`` at time ``t``.

    ``waypoints``: linear interpolation, held (velocity 0) before the first and after the
    last row; the velocity of a segment applies from its first row on. ``circle``: angle
    a = phase + direction speed / radius t, (x, y) = center + radius (cos a, sin a).
    ``figure_eight`` (lemniscate of Gerono): (x, y) = center + radius (sin a, sin a cos a).
    Both keep z = center z; velocities are the analytic derivatives."""
    if tr.kind == "waypoints":
        return _waypoint_state(np.asarray(tr.waypoints, float).reshape(-1, 4), t)
    c = np.asarray(tr.center, float)
    w = tr.direction * tr.speed / tr.radius
    a = tr.phase + w * t
    if tr.kind == "circle":
        pos = c + tr.radius * np.array([math.cos(a), math.sin(a), 0.0])
        vel = tr.radius * w * np.array([-math.sin(a), math.cos(a), 0.0])
    elif tr.kind == "figure_eight":
        pos = c + tr.radius * np.array([math.sin(a), math.sin(a) * math.cos(a), 0.0])
        vel = tr.radius * w * np.array([math.cos(a), math.cos(2 * a), 0.0])
    else:
        raise ValueError(f"unknown trajectory kind {tr.kind!r}")
    return pos, vel


def _waypoint_state(wp: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    times, pts = wp[:, 0], wp[:, 1:4]
    zero = np.zeros(3)
    if t < times[0] or len(times) == 1:
        return pts[0].copy(), zero
    if t >= times[-1]:
        return pts[-1].copy(), zero
    i = int(np.searchsorted(times, t, side="right")) - 1
    dt = times[i + 1] - times[i]
    vel = (pts[i + 1] - pts[i]) / dt
    return pts[i] + vel * (t - times[i]), vel


def trajectory_states(trajectories: Sequence[TrajectorySpec], t: float) -> np.ndarray:
    """(Na, 8) reference states at time ``t``: position, velocity, zero attitude."""
    out = np.zeros((len(trajectories), NX))
    for i, tr in enumerate(trajectories):
        pos, vel = trajectory_state(tr, t)
        out[i, 0:3], out[i, 3:6] = pos, vel
    return out


def reference_window(
    trajectories: Sequence[TrajectorySpec], t: float, horizon: int, ts: float
) -> np.ndarray:
    """The (N+1, Na, 8) window p's ``reference_trajectory`` block takes: row j is every
    agent's [px, py, pz, vx, vy, vz, 0, 0] at t + j Ts, j = 0..N."""
    return np.stack([trajectory_states(trajectories, t + j * ts) for j in range(horizon + 1)])


# --------------------------------------------------------------------------- events


def event_step(t: float, ts: float) -> int:
    """The step an event at time t happens at: the first k with k Ts >= t (as a reference
    change applies)."""
    return max(0, int(math.ceil(t / ts - 1e-9)))


@dataclass(frozen=True)
class EventOutcome:
    """What became of one scenario event: applied, or refused (a join only) and why."""

    step: int
    t: float  # the event's own time, s
    agent: int
    action: str  # leave | join
    position: tuple[float, float, float] | None  # join: where the agent was placed (or not)
    refused: bool
    message: str

    def to_dict(self) -> dict:
        return {
            "step": self.step,
            "t": self.t,
            "agent": self.agent,
            "action": self.action,
            "position": None if self.position is None else list(self.position),
            "refused": self.refused,
            "message": self.message,
        }


class Roster:
    """Who is in the swarm: all agents start active; the scenario's events (in time order,
    checked by the loader) take them out and put them back at the step they fall on."""

    def __init__(self, events: Sequence[EventSpec], agents: int, ts: float):
        self.events = tuple(events)
        self.ts = float(ts)
        self.active = np.ones(agents, dtype=bool)
        self.outcomes: list[EventOutcome] = []
        self._next = 0

    def out_at_start(self) -> np.ndarray:
        """(Na,) True for every agent whose events at step 0 leave it out of the swarm (as the
        loop applies them before the first solve)."""
        out = np.zeros(len(self.active), dtype=bool)
        for ev in self.events:
            if event_step(ev.t, self.ts) > 0:
                break
            out[ev.agent] = ev.action == "leave"
        return out

    def due(self, k: int) -> list[EventSpec]:
        """The events falling on step k (they are consumed)."""
        out = []
        while self._next < len(self.events) and event_step(self.events[self._next].t, self.ts) <= k:
            out.append(self.events[self._next])
            self._next += 1
        return out

    def leave(self, k: int, ev: EventSpec) -> EventOutcome:
        """Take ``ev.agent`` out of the swarm."""
        i = ev.agent
        if not self.active[i]:
            out = EventOutcome(k, ev.t, i, ev.action, None, True, f"agent {i} is already out")
        else:
            self.active[i] = False
            out = EventOutcome(k, ev.t, i, ev.action, None, False, f"agent {i} left")
        self.outcomes.append(out)
        return out

    def join(
        self,
        k: int,
        ev: EventSpec,
        position: np.ndarray,
        positions: np.ndarray,
        obstacles: np.ndarray,
        separation: SeparationSpec,
    ) -> EventOutcome:
        """Put ``ev.agent`` back at ``position`` unless that is inside another active
        agent's separation cylinder (horizontal distance < r_safety with |dz| < half_height,
        at the agents' true ``positions`` (Na, 3)) or inside an obstacle (its true row:
        horizontal distance < r with |dz| < l / 2); refused, it stays out."""
        i, pos = ev.agent, np.asarray(position, float)
        where = tuple(float(v) for v in pos)
        reason = _join_conflict(i, pos, positions, self.active, obstacles, separation)
        t_now = k * self.ts
        if reason is None:
            self.active[i] = True
            msg = f"agent {i} joined at {_fmt(where)}"
        else:
            msg = f"join of agent {i} at t = {t_now:.2f} s refused: {reason}; it stays out"
        out = EventOutcome(k, ev.t, i, ev.action, where, reason is not None, msg)  # type: ignore[arg-type]
        self.outcomes.append(out)
        return out


def _fmt(p: Sequence[float] | np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in p) + "]"


def _join_conflict(
    agent: int,
    pos: np.ndarray,
    positions: np.ndarray,
    active: np.ndarray,
    obstacles: np.ndarray,
    sep: SeparationSpec,
) -> str | None:
    """Why ``agent`` cannot appear at ``pos`` now, or None."""
    for j in np.flatnonzero(active):
        if j == agent:
            continue
        dh = float(np.hypot(*(positions[j, :2] - pos[:2])))
        dz = abs(float(positions[j, 2] - pos[2]))
        if dh < sep.r_safety and dz < sep.half_height:
            return (
                f"{_fmt(pos)} is inside agent {j}'s separation cylinder (horizontal "
                f"{dh:.3f} m < r_safety {sep.r_safety} m, |dz| {dz:.3f} m < half_height "
                f"{sep.half_height} m)"
            )
    for s, row in enumerate(np.asarray(obstacles, float).reshape(-1, ROW)):
        r, length = row[3], row[4]
        if r <= 0:
            continue
        dh = float(np.hypot(*(row[:2] - pos[:2])))
        if dh < r and abs(float(row[2] - pos[2])) < length / 2:
            return f"{_fmt(pos)} is inside obstacle {s} (horizontal {dh:.3f} m < radius {r} m)"
    return None
