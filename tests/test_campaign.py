"""Campaigns: the matrix and its errors, local and Dask runs with identical figures,
resume, failed flights, the table and the report."""

from __future__ import annotations

import contextlib
import json
import socket
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import PROBLEMS, ROOT
from support.logs import hover_log

from cli import main  # noqa: E402
from codegen.errors import ProblemFileError
from codegen.experiments.campaign import results
from codegen.experiments.campaign.executor import LocalExecutor
from codegen.experiments.campaign.flight import CrateBlob, run_batch
from codegen.experiments.campaign.matrix import (
    baseline_flights,
    parse_grid,
    parse_int_list,
    parse_scenarios,
    plan_campaign,
)
from codegen.experiments.campaign.run import FAILURE_NAME, run_campaign
from codegen.sim.log import SimLog
from codegen.verify import metrics

RANDOM = str(PROBLEMS / "random.yaml")
#: Tiny flights: 3 agents, 20 steps.
TINY = ("--agents", "3", "--steps", "20")
FIGURES = (
    "min_separation_m",
    "max_separation_violation_m",
    "min_obstacle_clearance_m",
    "max_obstacle_penetration_m",
    "tail_error_mean_m",
    "tail_error_max_m",
    "steps",
    "not_converged_share",
    "unreachable_share",
    "recovered_steps",
)


def _cli(*args: str):
    return CliRunner().invoke(main, ["campaign", *args], catch_exceptions=False)


def _figures(out: Path) -> dict[str, tuple]:
    return {r["flight_id"]: tuple(r[c] for c in FIGURES) for r in results.read_rows(out)}


# --------------------------------------------------------------------------- the matrix


def test_parse_ranges_lists_and_seed_ranges():
    assert parse_int_list("2-4,7", "--agents") == [2, 3, 4, 7]
    assert parse_int_list("5", "--seeds") == [5]
    assert parse_scenarios("random:3-5,swap:1,crossing,random:4") == [
        "random:3",
        "random:4",
        "random:5",
        "swap:1",
        "crossing",
    ]
    axes = parse_grid(["separation.margin=[0, 0.05]", "weights.Qu=[[5, 10, 10], [1, 1, 1]]"])
    assert axes[0].values == (0, 0.05) and axes[1].values == ([5, 10, 10], [1, 1, 1])
    with pytest.raises(ValueError, match="--agents 2-x"):
        parse_int_list("2-x", "--agents")
    with pytest.raises(ValueError, match="non-empty YAML list"):
        parse_grid(["separation.margin=0.1"])
    assert baseline_flights(10, 0.3) == [3, 6, 9] and baseline_flights(4, 1.0) == [0, 1, 2, 3]


def test_plan_expands_the_matrix_and_notes_fixed_agent_counts():
    camp = plan_campaign(
        RANDOM, (), "random:0-2,crossing", "3,5", "0-1", ["separation.margin=[0.05, 0.1]"], steps=20
    )
    # 2 variants x (3 random x 2 Na + crossing at its own 4 agents) x 2 seeds
    assert len(camp.flights) == 2 * (3 * 2 + 1) * 2
    assert {f.key.agents for f in camp.flights if f.key.scenario == "crossing"} == {4}
    assert any("crossing" in n and "fixed agent count (4)" in n for n in camp.notes)
    assert len({f.key.as_tuple() for f in camp.flights}) == len(camp.flights)
    assert len({f.key.variant_hash for f in camp.flights}) == 2
    assert len(camp.crate_specs) == 2 * 3  # one crate per variant and agent count
    f = next(f for f in camp.flights if f.key.scenario == "random:1" and f.key.agents == 5)
    assert f.spec.solver.max_time_ms is None and f.spec.agents == 5
    assert "--scenario random:1" in f.replay and "--set agents=5" in f.replay
    assert "--set solver.max_time_ms=null" in f.replay and "--set separation.margin=" in f.replay


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ("--grid", "separation.margn=[0, 0.1]"),
            "--grid separation.margn=[0, 0.1] (value 0): separation.margn: unknown key",
        ),
        (("--grid", "separation.margin=[0, abc]"), "separation.margin: expected a number"),
        (("--grid", "weights.Qx=[[1, 2]]"), "weights.Qx: expected 8 values"),
        (("--scenarios", "random:5-3"), "empty"),
        (("--scenarios", "nowhere"), "no scenario file or name 'nowhere'"),
        (("--scenarios", "randm:0"), "unknown scenario family"),
        (("--seeds", ""), "the campaign matrix is empty"),
        (("--grid", "separation.margin=[]"), "non-empty YAML list"),
    ],
)
def test_bad_input_exit_2_and_nothing_written(tmp_path, args, message):
    out = tmp_path / "camp"
    res = CliRunner().invoke(main, ["campaign", RANDOM, "--out", str(out), *TINY, *args])
    assert res.exit_code == 2, res.output
    assert message in res.output
    assert not out.exists()


def test_unreachable_scheduler_exit_2_and_nothing_written(tmp_path):
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "camp"
    res = CliRunner().invoke(
        main,
        ["campaign", RANDOM, "--out", str(out), *TINY, "--scheduler", f"tcp://127.0.0.1:{port}"],
    )
    assert res.exit_code == 2, res.output
    assert f"--scheduler tcp://127.0.0.1:{port}: cannot reach the Dask scheduler" in res.output
    assert not out.exists()


def test_a_flight_that_raises_in_the_worker_is_a_failed_row(tmp_path):
    camp = plan_campaign(RANDOM, (), "random:0", "3", None, steps=5)
    blob = CrateBlob("0" * 64, {"manifest.json": b"{}"})  # no library: the flight must fail
    (res,) = run_batch(camp.flights, camp.problem, blob)
    assert res.row["status"] == "failed" and res.row["error"] and res.log is None
    assert res.row["scenario"] == "random:0" and res.row["agents"] == 3


def test_flights_solve_on_one_thread_each(monkeypatch, tmp_path):
    """Flights run side by side on the cores: each flight's solver gets one thread."""
    import codegen.sim.controllers as controllers
    from codegen.experiments.campaign import flight as flight_mod

    seen = {}

    def fake_open(kind, crate_dir, **kw):
        seen.update(kind=kind, **kw)
        return object()

    monkeypatch.setattr(controllers, "open_solver", fake_open)
    camp = plan_campaign(RANDOM, (), "random:0", "3", None, steps=5)
    flight_mod._open(camp.flights[0], tmp_path)
    assert seen == {"kind": "inproc", "threads": 1} and flight_mod.FLIGHT_THREADS == 1


def test_fly_campaign_runs_inside_its_bar_and_always_closes_the_executor(monkeypatch, tmp_path):
    """fly_campaign: the executor named by workers / scheduler, the flights' bar told its
    description, run_campaign given the bar's callback (and the default crate root), the
    executor closed also when the run fails."""
    import codegen.experiments.campaign.run as run_mod

    events: list[tuple] = []

    class FakeExecutor:
        description = "3 fake workers"

        def close(self):
            events.append(("close",))

    def fake_open(workers, scheduler):
        events.append(("open", workers, scheduler))
        return FakeExecutor()

    def fake_run(camp, out, ex, crates, options, progress, built):
        o = options
        flags = (o.force, o.retry_failed, o.keep_worst, o.batch_size)
        events.append(("run", out, type(ex).__name__, crates, *flags))
        if o.force:
            raise KeyboardInterrupt
        progress(1, 0, len(camp.flights))
        built(1, 1, tmp_path, 0.5, True)
        return "result"

    monkeypatch.setattr(run_mod, "open_executor", fake_open)
    monkeypatch.setattr(run_mod, "run_campaign", fake_run)
    camp = plan_campaign(RANDOM, (), "random:0-1", "3", None, steps=5)

    def bar(total, where):
        events.append(("bar", total, where))
        return contextlib.nullcontext(lambda *a: events.append(("progress", *a)))

    built = lambda *a: events.append(("built", *a))  # noqa: E731
    options = run_mod.RunOptions(False, True, 4, 8)
    res = run_mod.fly_campaign(camp, "out", 2, None, None, options, bar, built)
    assert res == "result"
    assert events == [
        ("open", 2, None),
        ("bar", 2, "3 fake workers"),
        ("run", "out", "FakeExecutor", run_mod.DEFAULT_CRATES, False, True, 4, 8),
        ("progress", 1, 0, 2),
        ("built", 1, 1, tmp_path, 0.5, True),
        ("close",),
    ]
    events.clear()
    with pytest.raises(KeyboardInterrupt):
        run_mod.fly_campaign(
            camp, "out", None, "tcp://x:1", "crates", run_mod.RunOptions(True), flights_bar=bar
        )
    assert events[0] == ("open", None, "tcp://x:1") and events[-1] == ("close",)
    assert events[2][3] == "crates"


# --------------------------------------------------------------------------- running


@pytest.fixture(scope="module")
def crates_root(crates):
    """One crate root for this module's campaigns (the session cache's folder)."""
    return crates.root / "campaign"


@pytest.fixture(scope="module")
def local_run(tmp_path_factory, crates_root):
    """random:0-3, Na 3, 20 steps, 2 local workers, through the CLI."""
    out = tmp_path_factory.mktemp("camp") / "local2"
    res = _cli(
        RANDOM,
        "--out",
        str(out),
        "--scenarios",
        "random:0-3",
        *TINY,
        "--workers",
        "2",
        "--crates",
        str(crates_root),
        "--worst",
        "3",
    )
    assert res.exit_code == 0, res.output
    return out


def test_table_columns_and_figures_recomputed(local_run):
    df = pd.read_parquet(local_run / results.FLIGHTS)
    assert len(df) == 4 and set(df["status"]) == {"ok"}
    for col in (
        "problem",
        "variant",
        "scenario",
        "agents",
        "seed",
        "controller",
        "plant",
        "status",
        "error",
        "min_separation_m",
        "max_separation_violation_m",
        "min_obstacle_clearance_m",
        "max_obstacle_penetration_m",
        "tail_error_mean_m",
        "tail_error_max_m",
        "solve_ms_mean",
        "solve_ms_p99",
        "solve_ms_max",
        "steps_over_deadline",
        "grad_evals_mean",
        "grad_evals_max",
        "not_converged_share",
        "unreachable_share",
        "recovered_steps",
        "wall_s",
        "build_hash",
        "versions",
    ):
        assert col in df.columns, col
    assert set(df["plant"]) == {"model"} and set(df["controller"]) == {"crate"}
    assert (df["steps"] == 20).all() and (df["recovered_steps"] == 0).all()
    # the kept logs: recompute the figures in plain NumPy
    for fid in df.sort_values("safety_margin_m")["flight_id"][:3]:
        log = SimLog.load(local_run / results.LOGS / fid)
        row = df[df["flight_id"] == fid].iloc[0]
        dist, _ = metrics.pair_distances(log.x[:, :, :3], 1.0)
        assert row["min_separation_m"] == pytest.approx(float(dist.min()), abs=1e-12)
        assert row["solve_ms_max"] == pytest.approx(float(np.max(log.solve_time_ms)))
        assert row["grad_evals_max"] == float(np.max(log.grad_evaluations)) > 0
        assert row["grad_evals_mean"] == pytest.approx(float(np.mean(log.grad_evaluations)))
        assert "cnmpc-gen" in json.loads(row["versions"])


def test_workers_1_and_2_give_the_same_figures(local_run, crates_root, tmp_path):
    camp = plan_campaign(RANDOM, (), "random:0-3", "3", None, steps=20)
    ex = LocalExecutor(1)
    try:
        res = run_campaign(camp, tmp_path / "w1", ex, crates_root)
    finally:
        ex.close()
    assert res.ran == 4 and res.failed == 0
    assert _figures(tmp_path / "w1") == _figures(local_run)


def test_dask_cluster_gives_the_same_figures(local_run, crates_root, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(
        processes=True, n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        res = _cli(
            RANDOM,
            "--out",
            str(tmp_path / "dask"),
            "--scenarios",
            "random:0-3",
            *TINY,
            "--scheduler",
            cluster.scheduler_address,
            "--crates",
            str(crates_root),
        )
    assert res.exit_code == 0, res.output
    assert "Dask at tcp://127.0.0.1" in res.output
    rows = results.read_rows(tmp_path / "dask")
    assert len({r["worker"] for r in rows}) >= 1 and len(rows) == 4
    assert _figures(tmp_path / "dask") == _figures(local_run)


def test_resume_flies_only_what_is_missing(local_run, crates_root, tmp_path):
    out = tmp_path / "resume"
    first = _cli(
        RANDOM,
        "--out",
        str(out),
        "--scenarios",
        "random:0-1",
        *TINY,
        "--workers",
        "1",
        "--crates",
        str(crates_root),
    )  # the "interrupted" run
    assert first.exit_code == 0, first.output
    before = {r["flight_id"]: r["finished_at"] for r in results.read_rows(out)}
    again = _cli(
        RANDOM,
        "--out",
        str(out),
        "--scenarios",
        "random:0-3",
        *TINY,
        "--workers",
        "2",
        "--crates",
        str(crates_root),
    )
    assert again.exit_code == 0 and "flew 2 flights (2 already in the table)" in again.output
    rows = results.read_rows(out)
    assert len(rows) == 4 == len({results.key_of(r) for r in rows})  # no duplicates
    assert all(
        before[r["flight_id"]] == r["finished_at"] for r in rows if r["flight_id"] in before
    )  # nothing lost, nothing flown twice
    assert _figures(out) == _figures(local_run)
    forced = _cli(
        RANDOM,
        "--out",
        str(out),
        "--scenarios",
        "random:0-3",
        *TINY,
        "--workers",
        "2",
        "--crates",
        str(crates_root),
        "--force",
    )
    assert "flew 4 flights (0 already in the table)" in forced.output
    assert len(results.read_rows(out)) == 4


def test_killed_run_resumes_without_duplicates(crates_root, tmp_path):
    import subprocess
    import time

    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-c",
        "import cli; cli.main()",
        "campaign",
        RANDOM,
        "--out",
        str(out),
        "--scenarios",
        "random:0-11",
        "--agents",
        "3",
        "--steps",
        "60",
        "--workers",
        "1",
        "--batch-size",
        "1",
        "--crates",
        str(crates_root),
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(results.read_rows(out)) < 2:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    got = len(results.read_rows(out))
    assert 2 <= got < 12
    res = _cli(*cmd[4:])
    assert res.exit_code == 0, res.output
    rows = results.read_rows(out)
    assert len(rows) == 12 == len({results.key_of(r) for r in rows})


def test_failing_flight_is_a_failed_row_exit_1_and_reported(crates_root, tmp_path):
    out = tmp_path / "fail"
    res = _cli(
        RANDOM,
        "--out",
        str(out),
        "--scenarios",
        "random:0,swap:0",
        *TINY,
        "--set",
        "scenario.generator.swap.radius=[0.3, 0.4]",
        "--set",
        "scenario.generator.swap.spacing=0.5",
        "--workers",
        "2",
        "--crates",
        str(crates_root),
    )
    assert res.exit_code == 1, res.output
    assert "1 of 2 flights failed" in res.output
    rows = {r["scenario"]: r for r in results.read_rows(out)}
    assert rows["random:0"]["status"] == "ok"
    assert rows["swap:0"]["status"] == "failed" and "could not fit" in rows["swap:0"]["error"]
    fail = out / results.LOGS / rows["swap:0"]["flight_id"] / FAILURE_NAME
    assert "could not fit" in json.loads(fail.read_text())["error"]
    report = (out / "report.md").read_text()
    assert "## Failed flights" in report and rows["swap:0"]["flight_id"] in report


def test_report_names_the_worst_flights_and_their_logs_exist(local_run):
    rows = sorted(results.read_rows(local_run), key=lambda r: r["safety_margin_m"])
    report = (local_run / "report.md").read_text()
    assert "## The 3 worst flights" in report  # --worst 3
    section = report.split("worst flights", 1)[1]
    for r in rows[:3]:
        assert r["flight_id"] in section and r["replay"] in section
        assert (local_run / results.LOGS / r["flight_id"] / "log.json").is_file()
        # the kept flights have their interactive replay, linked from the report
        assert (local_run / results.LOGS / r["flight_id"] / "replay.html").is_file()
        assert f"{results.LOGS}/{r['flight_id']}/replay.html" in report
    assert not (local_run / results.LOGS / rows[3]["flight_id"]).exists()
    assert (local_run / "report" / "cdf_separation.png").is_file()
    # rebuilt from the table alone
    (local_run / "report.md").unlink()
    res = _cli(RANDOM, "--out", str(local_run), "--report-only", "--worst", "3")
    assert res.exit_code == 0 and (local_run / "report.md").read_text() == report


def test_replay_command_reproduces_the_flight(local_run, tmp_path):
    import shlex

    row = sorted(results.read_rows(local_run), key=lambda r: r["safety_margin_m"])[0]
    args = shlex.split(row["replay"])[2:] + [
        "--out",
        str(tmp_path / "replay"),
        "--no-plots",
        "--crate-dir",
        str(tmp_path / "crate"),
    ]
    res = CliRunner().invoke(main, ["simulate", *args])
    assert res.exit_code == 0, res.output
    log = SimLog.load(tmp_path / "replay")
    kept = SimLog.load(local_run / results.LOGS / row["flight_id"])
    assert np.array_equal(log.x, kept.x)


def test_problem_file_error_names_the_file(tmp_path):
    with pytest.raises(ProblemFileError, match="agents"):
        plan_campaign(RANDOM, ("agents=zero",), "random:0", None, None)


def test_log_predictions_keeps_the_plans_for_the_audit(crates_root, tmp_path):
    """--log-predictions: the kept logs hold every step's plan, the flight is unchanged, and
    the audit of the campaign folder compares those plans with the exact optimum's."""
    from codegen.experiments.audit import load_audit
    from codegen.sim.log import SimLog

    common = ("--scenarios", "random:1", "--agents", "3", "--steps", "6", "--workers", "1")
    common += ("--crates", str(crates_root), "--worst", "1")
    res = _cli(RANDOM, "--out", str(tmp_path / "plans"), *common, "--log-predictions")
    assert res.exit_code == 0, res.output
    assert _cli(RANDOM, "--out", str(tmp_path / "plain"), *common).exit_code == 0
    assert _figures(tmp_path / "plans") == _figures(tmp_path / "plain")
    (run,) = (tmp_path / "plans" / "logs").glob("*/log.json")
    log = SimLog.load(run)
    assert log.predictions is not None and log.predictions.shape[:1] == (6,)
    (plain,) = (tmp_path / "plain" / "logs").glob("*/log.json")
    assert SimLog.load(plain).predictions is None
    r = CliRunner().invoke(main, ["audit", str(tmp_path / "plans"), "--every", "3"])
    assert r.exit_code == 0, r.output
    steps = load_audit(run.parent)
    assert len(steps) == 2 and all(np.isfinite(s.plan_violation) for s in steps)


def test_infeasible_steps_have_their_share_and_are_not_failures(tmp_path):
    """A flight's Infeasible steps: their own share (infeasible_share), not counted as not
    converged; the report's solve table has a column for them."""
    from codegen.experiments.campaign.flight import figures
    from codegen.experiments.campaign.report import report_markdown

    statuses = ["Converged"] * 4 + ["Infeasible"] * 3 + ["ConvergedUnreachable"]
    statuses += ["NotConvergedIterations", "NoAnswer"]
    log = hover_log(statuses)
    f = figures(log, log.spec())
    assert f["infeasible_share"] == pytest.approx(0.3)
    assert f["unreachable_share"] == pytest.approx(0.1)
    assert f["not_converged_share"] == pytest.approx(0.2)
    assert "infeasible_share" in results.SCHEMA.names
    names = results.SCHEMA.names
    assert names.index("infeasible_share") == names.index("unreachable_share") + 1
    row = {name: None for name in names}
    row.update(
        f,
        problem="formation",
        variant="v",
        controller="crate",
        agents=2,
        status="ok",
        scenario="s",
        seed=0,
        flight_id="f0",
        replay="cnmpc-gen simulate ...",
    )
    table = results.to_table([row])
    assert table.column("infeasible_share").to_pylist() == [pytest.approx(0.3)]

    def solve_row(rows):
        lines = report_markdown(results.to_table(rows).to_pylist(), tmp_path, worst=1)
        lines = lines.splitlines()
        at = next(i for i, line in enumerate(lines) if "| not converged |" in line)
        cells = [c.strip() for c in lines[at].strip("|").split("|")]
        values = [c.strip() for c in lines[at + 2].strip("|").split("|")]
        return dict(zip(cells, values, strict=True))

    values = solve_row([row])
    assert values["infeasible"] == "30.00%" and values["not converged"] == "20.00%"
    assert values["unreachable"] == "10.00%"
    # Rows written before the column existed: no share, not an error.
    assert solve_row([{**row, "infeasible_share": None}])["infeasible"] == "-"
