"""The test tiers and the one crate cache: the unit tier cannot build, crates build once."""

from __future__ import annotations

import pytest
from conftest import CRATE_FIXTURES, UNIT_TIER_MESSAGE, pytest_collection_modifyitems

from codegen.backend.build import BuildResult, build
from codegen.spec.loader import load_problem
from support import crates as support_crates
from support.crates import PROBLEMS, CrateCache, cache_for, formation_overrides

pytest.register_assert_rewrite("conftest_server")  # as the server test modules do
from conftest_server import build_formation  # noqa: E402


def test_unit_tier_refuses_to_build(tmp_path):
    spec = load_problem(PROBLEMS / "formation.yaml", ["agents=2"])
    with pytest.raises(AssertionError, match="mark it `pytest.mark.crate`") as err:
        build(spec, tmp_path / "c")
    assert str(err.value) == UNIT_TIER_MESSAGE
    assert not list(tmp_path.iterdir())
    with pytest.raises(AssertionError, match="this test builds a crate"):
        build(spec, tmp_path / "c", force=True)  # force skips the cache lookup: cargo refuses


class _Item:
    def __init__(self, *fixturenames: str):
        self.fixturenames = list(fixturenames)
        self.markers: list[str] = []

    def add_marker(self, mark) -> None:
        self.markers.append(mark.name)


def test_crate_fixtures_in_the_closure_mark_the_test():
    server = _Item("server", "start_server", "crate4", "crates", "crate_cache", "tmp_path")
    overhead = _Item("crates_root", "crate_cache")
    unit = _Item("tmp_path", "monkeypatch")
    pytest_collection_modifyitems([server, overhead, unit])
    assert server.markers == ["crate"] and overhead.markers == ["crate"]
    assert unit.markers == []
    assert {"crates", "crates_root", "crate_cache"} == CRATE_FIXTURES


@pytest.fixture
def fake_build(monkeypatch):
    """support.crates.build replaced by a recorder (no cargo): the list of built dirs."""
    calls = []

    def fake(spec, crate_dir):
        calls.append(crate_dir)
        return BuildResult(crate_dir, None, False)

    monkeypatch.setattr(support_crates, "build", fake)
    return calls


def test_cache_builds_each_problem_once(tmp_path, fake_build):
    cache = CrateCache(tmp_path)
    spec, first = cache("formation.yaml", ("agents=2",))
    assert spec.agents == 2 and fake_build == [tmp_path / "formation_2_0"]
    assert cache("formation.yaml", ["agents=2"])[1] is first
    # Only the scenario differs: the problem hash, hence the crate, is the same.
    seeded, same = cache("formation.yaml", ("agents=2", "scenario.seed=7"))
    assert same is first and seeded.scenario.seed == 7 and len(fake_build) == 1
    cache("formation.yaml", ("agents=2", "solver.max_outer_iterations=5"))
    assert len(fake_build) == 2 and cache.built == fake_build


def test_server_crates_come_from_the_session_cache(tmp_path, fake_build):
    cache = cache_for(tmp_path)
    assert cache_for(tmp_path) is cache
    crate = build_formation(tmp_path, 3)
    assert cache("formation.yaml", formation_overrides(3))[1].crate_dir == crate
    spec, _ = cache("formation.yaml", formation_overrides(3))
    assert spec.solver.warm_start_duals is False and len(fake_build) == 1
