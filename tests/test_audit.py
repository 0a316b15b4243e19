"""The audit (codegen.experiments.audit, `cnmpc-gen audit`): the exact optimum on a flight's
own states tells solver failures from infeasible problems."""

from __future__ import annotations

import contextlib
import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PROBLEMS
from support.logs import hover_log

from cli import main
from codegen.experiments.audit import (
    AUDIT_JSON,
    AUDIT_MD,
    AuditStep,
    audit_log,
    audit_runs,
    audit_summary,
    format_audit,
    load_audit,
    plan_violations,
)
from codegen.sim.log import SimLog
from codegen.sim.loop import effective_spec, simulate
from codegen.spec.layout import NX, Layout
from codegen.spec.loader import load_problem
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference

HOVER = (9.82, 0.0, 0.0)


def _two_agents(gap: float, dz: float = 0.0):
    """Formation problem with 2 agents hovering `gap` apart (dz vertically), its p and the
    hover plan z, and the exact reference with the problem's own planning sets."""
    spec = load_problem(PROBLEMS / "formation.yaml", ["agents=2"])
    lay = Layout.from_spec(spec)
    x0 = np.zeros((2, NX))
    x0[:, 2] = 1.0
    x0[1, 1], x0[1, 2] = gap, 1.0 + dz
    p = lay.pack_p(x0, np.tile(HOVER, (2, 1)), x0, np.zeros((1, 5)))
    # Hover thrust holds altitude up to the drag-free model: the plan stays where it starts.
    z = np.tile(HOVER, lay.n_z // 3)
    return spec, p, z, IpoptReference(spec)


def test_plan_violations_measure_the_planning_sets():
    # r_safety 0.4 + margin 0.1: a hover 0.45 m apart is 0.05 m inside at every state.
    spec, p, z, ref = _two_agents(0.45)
    per_j, rate = plan_violations(spec, ref, p, z)
    assert per_j.shape == (spec.horizon.N,)
    np.testing.assert_allclose(per_j, 0.05, atol=1e-9)
    assert rate == 0.0
    # Far apart: nothing. One above the other by 1.08 m: inside L + vertical margin (1.1 m),
    # 0.02 m from its vertical edge (the shorter way out).
    assert plan_violations(spec, ref, *_two_agents(0.6)[1:3])[0].max() == 0.0
    spec, p, z, ref = _two_agents(0.45, dz=1.08)
    assert plan_violations(spec, ref, p, z)[0].max() == pytest.approx(0.02, abs=1e-6)
    assert plan_violations(spec, ref, *_two_agents(0.45, dz=1.12)[1:3])[0].max() == 0.0
    # A rate step after the first input (whose limits are hard) counts.
    z2 = z.copy()
    z2[3 * 2 * 3 + 1] = 0.2  # phi_ref of agent 0 at step 3: +0.2 against 0.07 rad
    assert plan_violations(spec, ref, p, z2)[1] == pytest.approx(0.2 - 0.07)


def test_plan_depths_count_the_violated_terms():
    """The one measure behind plan_violations: every term's depth, and how many exceed a
    tolerance."""
    spec, p, z, ref = _two_agents(0.45)
    d = metrics.plan_depths(spec, ref, p, z)
    n = spec.horizon.N
    assert d.positions.shape == (n, 1) and d.rate.shape == (n - 1, 2, 2)
    assert d.max() == pytest.approx(0.05) and d.num_violated(1e-3) == n
    assert d.num_violated(0.06) == 0
    z2 = z.copy()
    z2[3 * 2 * 3 + 1] = 0.2  # a rate step of agent 0 at step 3 (and back at step 4)
    d2 = metrics.plan_depths(spec, ref, p, z2)
    assert np.count_nonzero(d2.rate > 1e-3) == 2 and d2.max() == pytest.approx(0.2 - 0.07)
    assert d2.num_violated(1e-3) == np.count_nonzero(d2.positions > 1e-3) + 2
    # An active obstacle adds a column per agent.
    lay = Layout.from_spec(spec)
    blocks = lay.unpack_p(p)
    p3 = lay.pack_p(blocks["x0"], blocks["u_prev"], blocks["x_ref"], [[0, 0.45, 1, 0.3, 2]])
    d3 = metrics.plan_depths(spec, ref, p3, z)
    assert d3.positions.shape == (n, 3) and d3.num_violated(1e-3) == 2 * n


def test_depths_are_the_way_out_of_finite_cylinders():
    pos = np.array([[[0, 0, 1.0], [0.1, 0, 1.95], [5, 5, 1]]])  # pair 0-1: 0.3 / 0.05 inside
    np.testing.assert_allclose(metrics.separation_depth(pos, 0.4, 1.0), [0.05])
    assert metrics.separation_shortfall(pos, 0.4, 1.0) == pytest.approx(0.3)
    # Agent 1 is 0.05 m inside radially and axially, agent 0 0.034 m radially.
    obstacle = np.array([[0.1, 0.3, 1.0, 0.35, 2.0], [0, 0, 1, 0, 2]])  # the second inactive
    np.testing.assert_allclose(metrics.obstacle_depth(pos, obstacle), [0.05])
    r0 = 0.35 - np.hypot(0.1, 0.3)
    np.testing.assert_allclose(metrics.obstacle_depth(pos[:, :1], obstacle), [r0])
    np.testing.assert_allclose(metrics.obstacle_depth(pos, obstacle, margin=0.1), [r0 + 0.1])
    assert metrics.obstacle_depth(pos[:, 2:], obstacle).tolist() == [0.0]
    assert metrics.separation_depth(pos[:, :1], 0.4, 1.0).tolist() == [0.0]


def _step(k, status, exact, late=None, plan=float("nan"), tol=1e-3):
    late = exact if late is None else late
    return AuditStep(k, status, exact, late, "Solve_Succeeded", 1.0, plan, exact > tol)


def test_summary_crosses_status_and_verdict():
    steps = [
        _step(0, "Converged", 0.0),
        _step(1, "Converged", 0.0),
        _step(2, "NotConvergedIterations", 0.0),  # a solver failure
        _step(3, "NotConvergedIterations", 0.02, plan=0.025),
        _step(4, "ConvergedUnreachable", 0.01, late=0.0, plan=0.01),  # only j <= 2
        _step(5, "Converged", 0.002),  # converged although infeasible
    ]
    s = audit_summary(steps, 1e-3)
    assert s["table"]["Converged"] == {"feasible": 2, "infeasible": 1}
    assert s["table"]["NotConvergedIterations"] == {"feasible": 1, "infeasible": 1}
    assert s["infeasible_share"] == pytest.approx(3 / 6)
    assert s["infeasible_fixed_only_share"] == pytest.approx(1 / 6)
    assert s["failed_on_feasible_share"] == pytest.approx(1 / 6)
    assert s["failed_on_feasible_of_feasible"] == pytest.approx(1 / 3)
    assert s["converged_on_infeasible"] == 1
    assert s["plan_excess_on_infeasible_max"] == pytest.approx(0.005)
    assert s["plan_excess_on_infeasible_median"] == pytest.approx(0.0025)
    text = format_audit(s, "t")
    assert "| NotConvergedIterations | 1 | 1 |" in text
    assert "16.7 % of all steps, 33.3 % of the feasible ones" in text
    # Agreement: Converged on 2 of 3 feasible steps; ConvergedUnreachable on 1 of 3 infeasible.
    assert s["agreement"] == pytest.approx({"feasible": 2 / 3, "infeasible": 1 / 3})
    assert "| agreeing with the verdict | 66.7 % | 33.3 % |" in text


def test_infeasible_status_agrees_with_an_infeasible_verdict():
    """Infeasible is its own row; with ConvergedUnreachable it agrees with an infeasible
    verdict, and on a feasible OCP it is a wrong verdict (a solver failure)."""
    steps = [
        _step(0, "Converged", 0.0),
        _step(1, "Infeasible", 0.0),  # wrong: the exact plan meets the sets
        _step(2, "Infeasible", 0.03),
        _step(3, "Infeasible", 0.02, plan=0.021),
        _step(4, "ConvergedUnreachable", 0.01, late=0.0),
        _step(5, "NotConvergedIterations", 0.02),
    ]
    s = audit_summary(steps, 1e-3)
    assert list(s["table"]) == [
        "Converged",
        "NotConvergedIterations",
        "ConvergedUnreachable",
        "Infeasible",
    ]
    assert s["table"]["Infeasible"] == {"feasible": 1, "infeasible": 2}
    assert s["agreement"] == pytest.approx({"feasible": 1 / 2, "infeasible": 3 / 4})
    assert s["failed_on_feasible_share"] == pytest.approx(1 / 6)
    assert s["converged_on_infeasible"] == 0
    text = format_audit(s, "t")
    assert "| Infeasible | 1 | 2 |" in text
    assert "| agreeing with the verdict | 50.0 % | 75.0 % |" in text
    # No step of a verdict: no share.
    assert audit_summary(steps[:1], 1e-3)["agreement"]["feasible"] == 1.0
    assert "| agreeing with the verdict | 100.0 % | - |" in format_audit(
        audit_summary(steps[:1], 1e-3), "t"
    )


def _hover_log(statuses: list[str], tolerance: float) -> SimLog:
    """A 2-agent formation log without a solver (hovering in place) whose steps end with
    ``statuses``, its problem's infeasibility tolerance set to ``tolerance``."""
    return hover_log(statuses, tolerance)


def test_audit_runs_writes_each_run_and_pools_their_steps(tmp_path, monkeypatch):
    """Every run folder of the paths (a run, a campaign's kept logs) is audited in turn with
    its bar and written into its folder; the pooled summary counts all their steps at the
    given tolerance, else at the last run's own."""
    import codegen.experiments.audit as audit

    def fake_audit_log(log, every, tolerance, progress):
        # A step is as infeasible as its index says: k cm deep.
        ks = range(0, log.steps, every)
        out = []
        for c, k in enumerate(ks):
            tol = audit.verdict_tolerance(log.spec(), tolerance)
            out.append(_step(k, log.exit_status[k], 0.01 * k, tol=tol))
            if progress is not None:
                progress(c + 1, len(ks))
        return out

    monkeypatch.setattr(audit, "audit_log", fake_audit_log)
    run = tmp_path / "run"
    _hover_log(["Converged"] * 4, 0.015).save(run)
    camp = tmp_path / "camp"
    _hover_log(["NotConvergedIterations"] * 5, 0.025).save(camp / "logs" / "a")
    _hover_log(["Converged"] * 3, 0.025).save(camp / "logs" / "b")
    events: list[tuple] = []

    def bar(path, steps):
        events.append(("bar", path, steps))
        return contextlib.nullcontext(lambda i, n: events.append(("step", i, n)))

    res = audit_runs([run, camp], 2, None, bar, lambda r: events.append(("written", r.run)))
    runs = [run, camp / "logs" / "a", camp / "logs" / "b"]
    assert [r.run for r in res.runs] == runs
    assert [e for e in events if e[0] != "step"] == [
        e for r, n in zip(runs, (2, 3, 2), strict=True) for e in (("bar", r, n), ("written", r))
    ]
    assert events[1:3] == [("step", 1, 2), ("step", 2, 2)]
    for r in res.runs:
        assert r.md_path == r.run / AUDIT_MD and r.json_path == r.run / AUDIT_JSON
        assert r.md_path.read_text().startswith(f"# Audit: {r.run}")
        assert [s.k for s in load_audit(r.run)] == [s.k for s in r.steps]
    assert res.runs[0].summary["tolerance"] == 0.015
    assert res.runs[0].summary["table"]["Converged"] == {"feasible": 1, "infeasible": 1}
    # Pooled: 7 steps with each run's verdicts (2 cm is infeasible in the first run only),
    # quoted at the last run's tolerance.
    s = res.summary
    assert s["steps"] == 7 and s["tolerance"] == 0.025
    assert s["table"] == {
        "Converged": {"feasible": 3, "infeasible": 1},
        "NotConvergedIterations": {"feasible": 2, "infeasible": 1},
    }
    assert res.title == "3 flights, pooled"
    assert res.report() == format_audit(s, "3 flights, pooled")
    one = audit_runs([run], 4, 1e-3)
    assert one.title == str(run) and one.summary["tolerance"] == 1e-3
    assert [st.k for st in one.runs[0].steps] == [0]
    with pytest.raises(FileNotFoundError, match="no log.json"):
        audit_runs([tmp_path / "nothing"])
    with pytest.raises(ValueError, match="every must be >= 1"):
        audit_runs([run], 0)
    with pytest.raises(ValueError, match="no run folders"):
        audit_runs([])


@pytest.fixture(scope="module")
def flown(crates, tmp_path_factory):
    """A 40-step Na = 4 formation flight with its plans logged (the takeoff puts pairs inside
    the planning cylinder: some steps are infeasible)."""
    spec, res = crates("formation.yaml", ("solver.max_time_ms=null",))
    log = simulate(
        effective_spec(spec), res.crate_dir, "inproc", steps=40, seed=230, log_predictions=True
    )
    out = tmp_path_factory.mktemp("audit") / "run"
    log.save(out)
    return log, out


def test_audit_of_a_flight(flown):
    log, _ = flown
    steps = audit_log(log, every=2)
    assert [s.k for s in steps] == list(range(0, 40, 2))
    tol = log.spec().solver.infeasibility_tolerance
    assert any(s.infeasible for s in steps) and any(not s.infeasible for s in steps)
    for s in steps:
        assert s.status == log.exit_status[s.k]
        assert not s.exact_beaten, s  # on this flight IPOPT's plans are never worse
        assert s.exact_status == "Solve_Succeeded"
        # The least violation: the crate's own plan is never better than the exact one ...
        assert s.plan_violation >= s.exact_violation - 2e-4, s
        # ... and a step the crate reports Converged has a feasible OCP.
        if s.status == "Converged":
            assert s.exact_violation <= 2 * tol, s
        assert s.exact_violation_late <= s.exact_violation


def test_a_better_flight_plan_overrides_a_worse_local_minimum(flown, monkeypatch):
    # Make every exact plan look 5 cm deep: the flight's logged plans now beat it, and the
    # verdict follows them.
    import codegen.experiments.audit as audit

    real = audit.plan_violations
    monkeypatch.setattr(audit, "plan_violations", lambda *a: (real(*a)[0] + 0.05, real(*a)[1]))
    log, _ = flown
    steps = audit_log(log, every=8)
    tol = log.spec().solver.infeasibility_tolerance
    assert all(s.exact_beaten for s in steps)
    assert all(s.infeasible == (s.plan_violation > tol) for s in steps)
    assert any(not s.infeasible for s in steps)
    assert audit_summary(steps, tol)["exact_beaten"] == len(steps)


def test_cli_writes_the_audit_and_pools(flown, tmp_path):
    log, run = flown
    r = CliRunner().invoke(main, ["audit", str(run), "--every", "10"])
    assert r.exit_code == 0, r.output
    assert "| exit status | feasible OCP | infeasible OCP |" in r.output
    data = json.loads((run / AUDIT_JSON).read_text())
    assert [s["k"] for s in data["steps"]] == [0, 10, 20, 30]
    back = load_audit(run)
    assert [s.k for s in back] == [0, 10, 20, 30]
    assert audit_summary(back, 1e-3)["table"] == data["summary"]["table"]
    assert (run / AUDIT_MD).read_text().startswith(f"# Audit: {run}")
    # A campaign folder: its kept logs, pooled.
    camp = tmp_path / "camp"
    log.save(camp / "logs" / "a")
    log.save(camp / "logs" / "b")
    r = CliRunner().invoke(main, ["audit", str(camp), "--every", "20"])
    assert r.exit_code == 0, r.output
    assert "# Audit: 2 flights, pooled" in r.output and "4 steps re-solved" in r.output


def test_cli_refuses_bad_input(flown, tmp_path):
    log, run = flown
    r = CliRunner().invoke(main, ["audit", str(tmp_path)])
    assert r.exit_code == 2 and "no log.json" in r.output
    r = CliRunner().invoke(main, ["audit", str(run), "--every", "0"])
    assert r.exit_code == 2 and "--every" in r.output
    d = log.to_dict()
    d["problem"]["separation"]["recovery"] = 0.5
    bad = tmp_path / "adaptive"
    SimLog.from_dict(d).save(bad)
    r = CliRunner().invoke(main, ["audit", str(bad)])
    assert r.exit_code == 2 and "separation.recovery" in r.output
    assert not (bad / AUDIT_JSON).exists()
