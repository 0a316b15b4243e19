"""Shared fixtures and the test tiers.

Crates are built once per session through one cache (tests/support/crates.py). Tests fall
in two tiers: those marked `crate` build or run a crate (cargo); the rest, the unit tier
(`-m "not crate"`), must not: a guard makes any build() in them fail with a clear message.
A test gets the `crate` marker automatically when it uses a crate fixture (directly or
through other fixtures); tests that build by themselves carry `pytest.mark.crate`.
The run fails when the suite leaves a process behind (`_no_process_left_behind`).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from multiprocessing import forkserver, resource_tracker

import psutil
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


#: prctl option: orphaned descendants are reparented to this process instead of init, so the
#: session-end check also sees what a killed child process left running (Linux only).
PR_SET_CHILD_SUBREAPER = 36
#: Seconds a process still shutting down at session end gets before it counts as left behind.
LEFTOVER_GRACE_S = 5.0


def become_subreaper() -> None:
    """Make orphaned descendants this process's children (see PR_SET_CHILD_SUBREAPER)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)


def _own_helpers() -> set[int]:
    """multiprocessing's forkserver and resource tracker of this process: they end with it
    (their own children, e.g. pool workers, are not exempt)."""
    pids = (forkserver._forkserver._forkserver_pid, resource_tracker._resource_tracker._pid)
    return {p for p in pids if p}


def _running_descendants() -> list[psutil.Process]:
    """Descendants of this process still running; zombies among its children are reaped."""
    helpers = _own_helpers()
    out = []
    for proc in psutil.Process().children(recursive=True):
        try:
            if proc.status() == psutil.STATUS_ZOMBIE:
                with contextlib.suppress(ChildProcessError):  # a grandchild's: not ours
                    os.waitpid(proc.pid, os.WNOHANG)
                continue
        except psutil.NoSuchProcess:
            continue
        if proc.pid not in helpers:
            out.append(proc)
    return out


def leftover_processes(grace_s: float = LEFTOVER_GRACE_S) -> list[psutil.Process]:
    """The descendants still running after `grace_s` seconds for those shutting down."""
    procs = _running_descendants()
    if procs:
        psutil.wait_procs(procs, timeout=grace_s)
        procs = _running_descendants()
    return procs


def _describe(proc: psutil.Process) -> str:
    try:
        return f"pid {proc.pid} (parent {proc.ppid()}): {' '.join(proc.cmdline())[:300]}"
    except psutil.Error:
        return f"pid {proc.pid}: ended while listed"


@pytest.fixture(scope="session", autouse=True)
def _no_process_left_behind():
    """Fails the run when processes started by the suite still run at its end: lists them,
    then stops them."""
    become_subreaper()
    yield
    left = leftover_processes()
    if not left:
        return
    listing = "\n".join(_describe(p) for p in left)
    for proc in left:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    psutil.wait_procs(left, timeout=5)
    _running_descendants()  # reaps the zombies of the killed
    pytest.fail(f"the test suite left {len(left)} process(es) running:\n{listing}", pytrace=False)


__all__ = ["ACCURATE", "PROBLEMS", "ROOT"]
