"""Synthetic closed-loop logs for tests of the reporting surfaces (no solver, no crate)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from codegen.sim.log import SimLog
from codegen.spec.layout import NX
from codegen.spec.loader import load_problem

from .crates import PROBLEMS

HOVER = (9.82, 0.0, 0.0)


def hover_log(statuses: Sequence[str], tolerance: float | None = None) -> SimLog:
    """A 2-agent formation log without a solver (hovering in place) whose steps end with
    ``statuses``; ``tolerance``: its problem's infeasibility tolerance (None: the file's)."""
    spec = load_problem(PROBLEMS / "formation.yaml", ["agents=2"])
    k, na = len(statuses), spec.agents
    problem = spec.to_dict()
    if tolerance is not None:
        problem["solver"]["infeasibility_tolerance"] = tolerance
    return SimLog(
        t=np.arange(k + 1) * spec.horizon.ts,
        x=np.zeros((k + 1, na, NX)),
        u=np.tile(HOVER, (k, na, 1)),
        x_ref=np.zeros((k, na, NX)),
        u_prev0=np.tile(HOVER, (na, 1)),
        obstacles=np.zeros((0, 5)),
        solve_time_ms=np.ones(k),
        roundtrip_ms=np.ones(k),
        outer_iterations=np.ones(k, int),
        inner_iterations=np.ones(k, int),
        f_inf=np.zeros(k),
        exit_status=list(statuses),
        problem=problem,
        scenario=spec.scenario.to_dict(),
        seed=0,
        transport="synthetic",
    )
