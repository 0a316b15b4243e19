"""`cnmpc-gen bench` on a short run: every figure is produced and consistent with the log."""

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest

from codegen.errors import ProblemFileError
from codegen.experiments import BENCH_SCENARIOS
from codegen.experiments.bench import (
    CONFIGS,
    PAPER_TABLE,
    BenchCase,
    bench_cases,
    case_spec,
    parse_agents,
    parse_threads,
    run_bench,
    speedups,
    to_markdown,
)


def test_parse_agents():
    assert parse_agents("2-5") == [2, 3, 4, 5]
    assert parse_agents("2,4,6,9") == [2, 4, 6, 9]
    assert parse_agents("2-3,9") == [2, 3, 9]
    for bad in ("x", "1", "3-", ""):
        with pytest.raises(ValueError, match="--agents"):
            parse_agents(bad)


def test_parse_threads_and_thread_cases():
    assert parse_threads("1,2") == [1, 2]
    assert parse_threads("2, 1,2") == [2, 1]
    for bad in ("x", "0", "65", ""):
        with pytest.raises(ValueError, match="--threads"):
            parse_threads(bad)
    cases = bench_cases(["default"], [4, 9], ["line"], [1, 2])
    assert [(c.agents, c.threads, c.label) for c in cases] == [
        (4, 1, "default, 1 thread"),
        (4, 2, "default, 2 threads"),
        (9, 1, "default, 1 thread"),
        (9, 2, "default, 2 threads"),
    ]
    assert cases[0].flight == cases[1].flight != cases[2].flight


def test_speedups_pair_the_thread_counts_of_one_flight():
    def row(agents, threads, times, fp="f"):
        return {
            "config": "default",
            "scenario": "line",
            "agents": agents,
            "threads": threads,
            "fingerprint": fp,
            "solve_ms_steps": times,
        }

    rows = [
        row(9, 1, [2.0, 4.0]),
        row(9, 2, [1.0, 4.0]),
        row(25, 1, [9.0, 9.0]),
        row(25, 2, [6.0, 6.0], fp="other"),
        row(50, None, [30.0]),
    ]
    ups = speedups(rows)
    assert [(u["agents"], u["threads"]) for u in ups] == [(9, (1, 2)), (25, (1, 2))]
    assert ups[0]["speedup_mean"] == pytest.approx(6.0 / 5.0)
    assert ups[0]["speedup_median_step"] == pytest.approx(1.5)
    assert ups[0]["identical"] and not ups[1]["identical"]


def _fake_row(case, steps):
    """A bench row of the shape run_case returns, without a build or a flight."""
    times = [1.0 + case.agents + (case.threads or 1)] * steps
    stats = {"mean": times[0], "median": times[0], "p99": times[0], "max": times[0]}
    return {
        "config": case.config,
        "scenario": case.scenario,
        "label": case.label,
        "agents": case.agents,
        "threads": case.threads,
        "fingerprint": f"fp{case.agents}",
        "solve_ms_steps": times,
        "steps": steps,
        "solve_ms": stats,
        "over_deadline": 0,
        "outer": {"mean": 1.0, "max": 1},
        "inner": {"mean": 10.0, "max": 10},
        "grad_evaluations": None,
        "separation_violation_m": 0.0,
        "obstacle_penetration_m": 0.0,
        "final_error_m": 0.01,
        "build_s": 1.0,
        "c_size_bytes": 2048,
        "exit_status": {"Converged": steps},
    }


def test_status_column_shows_infeasible_apart_from_not_converged():
    """C / U / I / other: Infeasible has its own count and is not counted as not converged."""
    row = _fake_row(BenchCase("default", 4), 10)
    row["exit_status"] = {
        "Converged": 5,
        "ConvergedUnreachable": 1,
        "Infeasible": 3,
        "NotConvergedIterations": 1,
    }
    meta = {"date": "today", "machine": "test", "seed_text": "seed 0"}
    md = to_markdown([row], meta)
    assert "| status C / U / I / other (not converged) |" in md
    header = next(line for line in md.splitlines() if line.startswith("| Na |"))
    cells = next(line for line in md.splitlines() if line.startswith("| 4 |"))
    assert header.count("|") == cells.count("|") == 18  # one cell per column
    assert "| 5 / 1 / 3 / 1 (10.0%) |" in md


def test_run_bench_flies_each_case_in_its_bar_and_reports_each_row(tmp_path, monkeypatch):
    """run_bench: every case in bench_cases' order inside step_bar(label, steps), its row
    handed to row_done as it comes; the speed-ups of the thread counts and the files."""
    import codegen.experiments.bench as bench

    events: list[tuple] = []

    def fake_run_case(case, steps, seed, crate_root, baseline_steps, progress):
        events.append(("fly", case.label, case.agents, seed, crate_root, baseline_steps))
        if progress is not None:
            progress(1, steps, 0.0, 1.0)
        return _fake_row(case, steps)

    monkeypatch.setattr(bench, "run_case", fake_run_case)

    def bar(label, steps):
        events.append(("bar", label, steps))
        return contextlib.nullcontext(lambda *a: events.append(("step", label)))

    res = run_bench(
        [2, 3],
        steps=4,
        seed=7,
        baseline="ipopt",
        out=tmp_path / "b",
        configs=("default",),
        baseline_steps=2,
        crate_root=tmp_path / "crates",
        plots=False,
        threads=(1, 2),
        step_bar=bar,
        row_done=lambda case, row: events.append(("row", case.label, row["agents"])),
    )
    cases = [("default, 1 thread", 2), ("default, 2 threads", 2)]
    cases += [("default, 1 thread", 3), ("default, 2 threads", 3)]
    assert events == [
        e
        for label, na in cases
        for e in (
            ("bar", f"{label} Na={na}", 4),
            ("fly", label, na, 7, tmp_path / "crates", 2),
            ("step", f"{label} Na={na}"),
            ("row", label, na),
        )
    ]
    assert [(r["agents"], r["threads"]) for r in res.rows] == [(2, 1), (2, 2), (3, 1), (3, 2)]
    assert [(u["agents"], u["threads"], u["identical"]) for u in res.speedups] == [
        (2, (1, 2), True),
        (3, (1, 2), True),
    ]
    assert res.paths == [tmp_path / "b" / "bench.json", tmp_path / "b" / "bench.md"]
    assert res.markdown == tmp_path / "b" / "bench.md" and "## Threads" in res.markdown.read_text()
    assert json.loads(res.paths[0].read_text())["rows"] == res.rows
    # No configurations or scenarios named: all configurations, on the line; no bar given.
    events.clear()
    res = run_bench([2], 3, 0, None, tmp_path / "c", plots=False)
    assert [e[1] for e in events] == list(CONFIGS)
    assert all(e[4:] == (Path("generated") / "bench", 0) for e in events)
    assert [r["scenario"] for r in res.rows] == ["line"] * len(CONFIGS)


@pytest.mark.crate
def test_bench_threads_fly_identical_flights(tmp_path):
    out = tmp_path / "bench"
    rows = run_bench(
        [2],
        steps=12,
        seed=2,
        baseline=None,
        out=out,
        configs=("default",),
        crate_root=tmp_path / "crates",
        plots=False,
        threads=(1, 2),
    ).rows
    assert [r["threads"] for r in rows] == [1, 2]
    assert rows[0]["fingerprint"] == rows[1]["fingerprint"]
    assert len(rows[0]["solve_ms_steps"]) == 12
    md = (out / "bench.md").read_text()
    assert "## Threads" in md and "| default | line | 2 | 1 -> 2 |" in md
    assert md.rstrip().endswith("| yes |")


@pytest.mark.crate
def test_short_bench_writes_table_json_and_plots(tmp_path):
    out = tmp_path / "bench"
    rows = run_bench(
        [2],
        steps=20,
        seed=3,
        baseline="ipopt",
        out=out,
        baseline_steps=3,
        crate_root=tmp_path / "crates",
    ).rows
    assert [r["config"] for r in rows] == list(CONFIGS)
    for r in rows:
        t = r["solve_ms"]
        assert 0 < t["median"] <= t["p99"] <= t["max"] and t["mean"] <= t["max"]
        assert r["steps"] == 20 and sum(r["exit_status"].values()) == 20
        assert r["ipopt"]["steps"] == 3 and r["ipopt"]["ratio_mean"] > 1
        assert r["paper_ms"] == {"mean": PAPER_TABLE[2][0], "max": PAPER_TABLE[2][1]}
        assert r["c_size_bytes"] > 0 and r["build_s"] > 0
    data = json.loads((out / "bench.json").read_text())
    assert data["rows"] == rows and "cores" in data["meta"]["machine"]
    md = (out / "bench.md").read_text()
    assert "## `paper`" in md and "## `default`" in md and "other hardware" in md
    assert (out / "bench_time.png").stat().st_size > 10_000
    assert (out / "bench_violation.png").stat().st_size > 10_000


def test_grid_cases_fly_the_grid_route():
    spec = case_spec(BenchCase("default", 4, "grid"))
    np.testing.assert_allclose(
        spec.scenario.start,
        [[0.25, -0.25, 0], [0.25, 0.25, 0], [-0.25, -0.25, 0], [-0.25, 0.25, 0]],
    )
    assert spec.solver.max_time_ms is None and spec.agents == 4
    line = case_spec(BenchCase("default", 4))
    assert line.scenario.start != spec.scenario.start
    assert [c.label for c in bench_cases(["default"], [4], ["line", "grid"])] == [
        "default",
        "default, grid",
    ]
    with pytest.raises(ValueError, match="unknown scenario 'ring'"):
        bench_cases(["default"], [4], ["ring"])


@pytest.mark.parametrize("na", [2, 9, 25])
def test_wide_line_is_the_formation_route_with_room_beyond_the_planning_radius(na):
    """line_wide: the formation's start, take-off and route, only 0.7 m apart (0.2 m more than
    the shipped planning radius r_safety + margin), at any Na."""
    line, wide = (
        case_spec(BenchCase("default", na)),
        case_spec(BenchCase("default", na, "line_wide")),
    )
    s_line, s_wide = line.scenario, wide.scenario
    for a, b in [(s_line.start, s_wide.start)] + [
        (r.positions, q.positions)
        for r, q in zip(s_line.references, s_wide.references, strict=True)
    ]:
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(b[:, [0, 2]], a[:, [0, 2]])  # same x and height
        np.testing.assert_allclose(b[:, 1], a[:, 1] * 0.7 / 0.5)  # centred line, wider
    assert [r.at for r in s_wide.references] == [r.at for r in s_line.references]
    assert s_wide.obstacles == s_line.obstacles and s_wide.duration == s_line.duration
    gap = np.diff(np.asarray(s_wide.start)[:, 1]).min() if na > 1 else np.inf
    planning = wide.separation.r_safety + wide.separation.margin
    assert gap == pytest.approx(planning + 0.2)


def test_cli_scenario_choices_are_the_bench_scenarios():
    from click.testing import CliRunner

    from cli import main

    out = CliRunner().invoke(main, ["bench", "--scenario", "ring"])
    assert out.exit_code == 2
    for name in BENCH_SCENARIOS:
        assert f"'{name}'" in out.output


@pytest.mark.crate
def test_bench_reports_line_and_grid_side_by_side(tmp_path):
    out = tmp_path / "bench"
    rows = run_bench(
        [2],
        steps=10,
        seed=1,
        baseline=None,
        out=out,
        configs=("default",),
        crate_root=tmp_path / "crates",
        plots=False,
        scenarios=("line", "grid"),
    ).rows
    assert [(r["scenario"], r["label"]) for r in rows] == [
        ("line", "default"),
        ("grid", "default, grid"),
    ]
    md = (out / "bench.md").read_text()
    assert "## `default`" in md and "## `default, grid`" in md


def test_bench_set_applies_to_every_case_and_bad_keys_are_named(tmp_path):
    """`cnmpc-gen bench --set KEY=VALUE`: every case's problem takes the override on top of
    its configuration; bench.md says so; a key the problem file does not take fails before
    anything is built, naming it."""
    cases = bench_cases(
        ["paper", "default"],
        [3],
        ["line", "grid"],
        overrides=["solver.max_gradient_evaluations=50"],
    )
    assert len(cases) == 4
    for case in cases:
        spec = case_spec(case)
        assert spec.solver.max_gradient_evaluations == 50 and spec.agents == 3
    assert case_spec(cases[0]).solver.method == "penalty"  # the configuration still applies
    with pytest.raises(ValueError, match="--set agents=9: the benchmark takes the agent"):
        bench_cases(["default"], [3], overrides=["agents=9"])
    with pytest.raises(ProblemFileError, match="solver.max_gradient_evaluation"):
        bench_cases(["default"], [3], overrides=["solver.max_gradient_evaluation=50"])
    meta = {"date": "today", "machine": "this one", "seed_text": "seed 0"}
    md = to_markdown([], {**meta, "overrides": ["solver.max_gradient_evaluations=50"]})
    assert "`--set solver.max_gradient_evaluations=50`" in md


def test_bench_cli_rejects_a_bad_set_with_exit_2(tmp_path):
    from click.testing import CliRunner

    from cli import main

    r = CliRunner().invoke(
        main, ["bench", "--agents", "2", "--set", "solver.nope=1", "--out", str(tmp_path / "b")]
    )
    assert r.exit_code == 2, r.output
    assert "solver.nope" in r.output
    assert not (tmp_path / "b").exists()
