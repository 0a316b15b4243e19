"""Shared fixtures: crates are built once per session (build is cached by content hash)."""

from __future__ import annotations

from pathlib import Path

import pytest

from codegen.backend.build import build
from codegen.spec.loader import load_problem

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
#: Settings that solve the OCP to IPOPT's accuracy: augmented Lagrangian on the normalized
#: constraint families, enough outer iterations, no time limit (deterministic), nominal radii
#: (the comparison states put agents 0.42 m apart: feasible without a margin), and no
#: unreachable-term detection (a closed-loop device: these problems are all feasible).
ACCURATE = ("separation.margin=0", "obstacles.margin=0",
            "solver.method=alm", "solver.scaling=normalized",
            "solver.max_outer_iterations=12", "solver.infeasibility_tolerance=2e-4",
            "solver.tolerance=1e-5", "solver.max_inner_iterations=500",
            "solver.unreachable_ratio=null",
            "solver.max_time_ms=null")


@pytest.fixture(scope="session")
def crates(tmp_path_factory):
    """crates(problem_file, overrides) -> (spec, BuildResult), built once per session."""
    root = tmp_path_factory.mktemp("crates")
    cache: dict = {}

    def get(problem: str = "formation.yaml", overrides=()):
        key = (problem, tuple(overrides))
        if key not in cache:
            spec = load_problem(PROBLEMS / problem, list(overrides))
            cache[key] = (spec, build(spec, root / f"{spec.name}_{spec.agents}_{len(cache)}"))
        return cache[key]

    return get


@pytest.fixture(scope="session")
def accurate():
    """The ACCURATE overrides (see above)."""
    return ACCURATE
