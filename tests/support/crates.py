"""The one crate cache of a test session: every crate fixture builds through it.

A crate costs ~10 s of cargo, so each distinct problem is built once per session, into one
session root. Requests are keyed by (problem file, overrides); two requests whose specs have
the same problem hash (e.g. differing only in the scenario) share one crate, as build() would.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from codegen.backend.build import BuildResult, build, problem_hash
from codegen.spec.loader import load_problem
from codegen.spec.models import ProblemSpec

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = ROOT / "problems"
#: The server/client tests' formation crate: without the dual warm start, so a warm start is
#: exactly the shifted previous solution (the protocol tests compare it with a client guess).
FORMATION_NO_DUAL_WARM_START = ("solver.warm_start_duals=false",)


def formation_overrides(agents: int) -> tuple[str, ...]:
    """Overrides of the server tests' formation crate with `agents` agents."""
    return (f"agents={agents}", *FORMATION_NO_DUAL_WARM_START)


@dataclass
class CrateCache:
    """crates(problem, overrides) -> (spec, BuildResult); each crate built once, under root."""

    root: Path
    _by_key: dict[tuple[str, tuple[str, ...]], tuple[ProblemSpec, BuildResult]] = field(
        default_factory=dict
    )
    _by_hash: dict[str, BuildResult] = field(default_factory=dict)

    def get(self, problem: str = "formation.yaml", overrides=()) -> tuple[ProblemSpec, BuildResult]:
        key = (problem, tuple(overrides))
        if key not in self._by_key:
            spec = load_problem(PROBLEMS / problem, list(key[1]))
            digest = problem_hash(spec)
            if digest not in self._by_hash:
                crate_dir = self.root / f"{spec.name}_{spec.agents}_{len(self._by_hash)}"
                self._by_hash[digest] = build(spec, crate_dir)
            self._by_key[key] = (spec, self._by_hash[digest])
        return self._by_key[key]

    __call__ = get

    @property
    def built(self) -> list[Path]:
        """The crate folders built so far (one per distinct problem hash)."""
        return [r.crate_dir for r in self._by_hash.values()]


_CACHES: dict[Path, CrateCache] = {}


def cache_for(root: Path) -> CrateCache:
    """The session's cache rooted at `root` (created on first use)."""
    root = Path(root)
    if root not in _CACHES:
        _CACHES[root] = CrateCache(root)
    return _CACHES[root]


__all__ = [
    "FORMATION_NO_DUAL_WARM_START",
    "PROBLEMS",
    "ROOT",
    "CrateCache",
    "cache_for",
    "formation_overrides",
]
