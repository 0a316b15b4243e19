"""Shared fixtures and the test tiers.

Crates are built once per session through one cache (tests/support/crates.py). Tests fall
in two tiers: those marked `crate` build or run a crate (cargo); the rest, the unit tier
(`-m "not crate"`), must not: a guard makes any build() in them fail with a clear message.
A test gets the `crate` marker automatically when it uses a crate fixture (directly or
through other fixtures); tests that build by themselves carry `pytest.mark.crate`.
"""

from __future__ import annotations

import pytest
from support.crates import PROBLEMS, ROOT, CrateCache, cache_for

import codegen.backend.build as _build_module

#: Settings that solve the OCP to IPOPT's accuracy: augmented Lagrangian on the normalized
#: constraint families, enough outer iterations, no time limit (deterministic), nominal radii
#: (the comparison states put agents 0.42 m apart: feasible without a margin), and no
#: unreachable-term detection (a closed-loop device: these problems are all feasible).
ACCURATE = (
    "separation.margin=0",
    "obstacles.margin=0",
    "solver.method=alm",
    "solver.scaling=normalized",
    "solver.max_outer_iterations=12",
    "solver.infeasibility_tolerance=2e-4",
    "solver.tolerance=1e-5",
    "solver.max_inner_iterations=500",
    "solver.unreachable_ratio=null",
    "solver.max_time_ms=null",
)
#: Fixtures that build crates: every fixture building one depends on one of these.
CRATE_FIXTURES = frozenset({"crate_cache", "crates", "crates_root"})
UNIT_TIER_MESSAGE = (
    "this test builds a crate: mark it `pytest.mark.crate` or use the "
    "`crates` fixture (tests/conftest.py)"
)


def pytest_collection_modifyitems(items) -> None:
    """Mark `crate` every test whose fixture closure holds a crate-building fixture."""
    for item in items:
        if CRATE_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.crate)


def _refuse_build(*args, **kwargs):
    raise AssertionError(UNIT_TIER_MESSAGE)


@pytest.fixture(autouse=True)
def _unit_tier_guard(request):
    """In the unit tier, build() fails at its first step (cache lookup), cached or not."""
    if request.node.get_closest_marker("crate"):
        yield
        return
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_build_module, "is_cached", _refuse_build)
        mp.setattr(_build_module, "cargo_build", _refuse_build)
        yield


@pytest.fixture(scope="session")
def crate_cache(tmp_path_factory) -> CrateCache:
    """The session's one crate cache (rooted in a session tmp folder)."""
    return cache_for(tmp_path_factory.mktemp("crates"))


@pytest.fixture(scope="session")
def crates(crate_cache):
    """crates(problem_file, overrides) -> (spec, BuildResult), built once per session."""
    return crate_cache


@pytest.fixture(scope="session")
def accurate():
    """The ACCURATE overrides (see above)."""
    return ACCURATE


__all__ = ["ACCURATE", "PROBLEMS", "ROOT"]
