"""Demonstration states: a parameter p near the action of a problem's scenario.

`cnmpc-gen solve` uses these to show one solve where constraints matter, before (or without)
a closed-loop simulation.
"""

from __future__ import annotations

import numpy as np

from codegen.spec.layout import NU, NX, Layout
from codegen.spec.models import ProblemSpec


def _state(positions, velocity) -> np.ndarray:
    x = np.zeros((len(positions), NX))
    x[:, :3] = np.asarray(positions, float)
    x[:, 3:6] = velocity
    return x


def snapshot_parameter(spec: ProblemSpec, at: float | None = None) -> tuple[np.ndarray, str]:
    """(p, description). With `at`: the scenario's start at rest with the reference in force at
    time `at`. Without: the start line moved to 1 m before the first obstacle, flying at 1 m/s
    towards the final reference (obstacle and separation terms active)."""
    lay = Layout.from_spec(spec)
    sc = spec.scenario
    if sc is None:
        raise ValueError(f"problem {spec.name!r} has no scenario section to take a state from")
    obstacles = [c.as_param() for c in sc.obstacles]
    u_prev = np.tile(np.asarray(spec.u_ref, float), (spec.agents, 1))
    final = np.asarray(sc.references[-1].positions, float)
    if at is not None:
        x0 = _state(sc.start, 0.0)
        ref = np.asarray(sc.reference_at(at), float)
        where = f"the scenario start with the reference of t = {at:g} s"
    else:
        start = np.asarray(sc.start, float)
        if obstacles:
            ox, oy, oz, r, _ = obstacles[0]
            direction = final.mean(axis=0) - start.mean(axis=0)
            direction[2] = 0.0
            norm = np.linalg.norm(direction)
            direction = direction / norm if norm > 0 else np.array([1.0, 0.0, 0.0])
            centre = np.array([ox, oy, final[:, 2].mean()]) - direction * (r + 1.0)
            pos = start - start.mean(axis=0) + centre
            pos[:, 2] = final[:, 2]
            x0 = _state(pos, direction * 1.0)
            where = "1 m before the first obstacle, flying at 1 m/s"
        else:
            x0 = _state(start, 0.0)
            where = "the scenario start"
        ref = final
    x_ref = np.zeros((spec.agents, NX))
    x_ref[:, :3] = ref
    p = lay.pack_p(x0, u_prev.reshape(spec.agents, NU), x_ref, obstacles)
    return p, where
