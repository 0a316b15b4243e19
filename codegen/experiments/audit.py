"""Which steps of a flight could converge at all: the exact optimum on the flight's own states.

A step that ends ``NotConverged*``, ``ConvergedUnreachable`` or ``Infeasible`` is a solver
failure only if its OCP had a solution meeting the planning constraints. Plant noise often puts
the measured state where none exists (a pair already inside the planning cylinder, whose first
predicted positions no input can move), and then any solver must leave a violation. The audit
tells the two apart: for every audited step of a closed-loop log it solves the OCP at the
parameter the controller sent with IPOPT (:class:`codegen.verify.ipopt.IpoptReference`: the
crate's own planning sets, i.e. the hard radii with their margins, finite cylinders, the
half-height plus its vertical margin, and L1 slacks priced at ``SLACK_WEIGHT`` so that it always
answers), and computes in NumPy, from the inputs IPOPT returns, how far that plan violates the
planning sets. Above ``solver.infeasibility_tolerance`` the step's OCP is *infeasible*: the
exact plan, a local minimiser of cost plus L1 violation warm-started like a controller (as any
NMPC solver's answer is local), does not meet the sets.

IPOPT is a local solver: when the log has the flight's own plans (``--log-predictions``) and
one violates the sets less than IPOPT's, the verdict takes it (and the step is counted as
``exact_beaten``). The report crosses the flight's exit statuses with that verdict and gives,
per verdict, the share of steps whose status agrees with it (:data:`AGREES`: ``Converged`` on a
feasible OCP; ``Infeasible`` or ``ConvergedUnreachable`` on an infeasible one).
In a changing world the parameters are each step's as sent (:meth:`SimLog.parameters`:
moving obstacles with their velocities, inactive flags, trajectory windows), so the exact
plan sees what the controller saw; the flight's own plan is judged as the OCP predicts
(obstacles advanced at their velocities, inactive agents left out), and the warm start
drops an agent's inputs (hover) when it leaves or joins.
Adaptive margins (``separation.recovery``) plan per pair with sets IPOPT does not model:
refused. :func:`audit_runs` audits several run folders and pools their steps, showing progress
through callbacks only.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from codegen.experiments import no_bar
from codegen.runtime.client import CONVERGED, CONVERGED_UNREACHABLE, EXIT_STATUSES, INFEASIBLE
from codegen.sim.log import LOG_NAME, SimLog, json_ready
from codegen.spec.layout import Layout
from codegen.spec.models import ProblemSpec
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference
from codegen.verify.ipopt_controller import hover_agents, inactive_flags
from codegen.verify.metrics import plan_violations

__all__ = [
    "AGREES",
    "AUDIT_JSON",
    "AUDIT_MD",
    "FIXED_STATES",
    "AuditBar",
    "AuditStep",
    "PooledAudit",
    "RunAudit",
    "audit_log",
    "audit_runs",
    "audit_summary",
    "find_runs",
    "format_audit",
    "load_audit",
    "plan_violations",
    "verdict_tolerance",
    "write_audit",
]

AUDIT_JSON = "audit.json"
AUDIT_MD = "audit.md"
#: Predicted states j = 1..FIXED_STATES that no input can move by more than 0.3 mm (forward
#: Euler: the position at j = 1 depends on x0 alone, at j = 2 on the thrust along the current
#: tilt; docs/solver.md "Unreachable terms"). A violation there comes with the state.
FIXED_STATES = 2
#: The exit statuses that agree with each verdict (infeasible: True): a feasible OCP should end
#: Converged; on an infeasible one the solver should say so (Infeasible) or leave only terms it
#: cannot influence violated (ConvergedUnreachable).
AGREES = {False: frozenset({CONVERGED}), True: frozenset({INFEASIBLE, CONVERGED_UNREACHABLE})}
#: By how much (m) the flight's own plan must violate less than the exact one to count as
#: better (IPOPT solves to 1e-6; the plans are compared at the positions only).
_BEATEN = 1e-4

#: progress(done, total) after every audited step of one log.
Progress = Callable[[int, int], None]
#: audit_bar(run, steps): a context yielding :func:`audit_log`'s progress callback for one run.
AuditBar = Callable[[Path, int], AbstractContextManager[Progress | None]]


@dataclass(frozen=True)
class AuditStep:
    """One audited step. Violations of the planning sets: depth inside a cylinder in metres
    (the distance to leave it, radial or vertical), rate excess in radians."""

    k: int
    status: str  #: the flight's exit status at this step
    exact_violation: float  #: the exact plan's largest violation, j = 1..N
    exact_violation_late: float  #: the same over j > FIXED_STATES (inputs can act there)
    exact_status: str  #: IPOPT's return status
    exact_ms: float
    plan_violation: float  #: the flight's own plan (separation and obstacles; NaN if unlogged)
    #: the least of the two plans' violations above the tolerance: neither meets the sets
    infeasible: bool
    #: the flight's plan violates less than the exact one (IPOPT's local minimum is worse)
    exact_beaten: bool = False


def _position_violations(
    xs: np.ndarray, p: np.ndarray, lay: Layout, ts: float, ref: IpoptReference
) -> np.ndarray:
    """Per state j = 1..N of a plan's positions xs (N, Na, 3) sent with parameter p: the
    deepest pair or point inside a planning cylinder, as the distance it must move to leave
    it (radial or vertical, whichever is shorter). As the OCP predicts them: the active
    agents only, obstacle s at (ox + vx j ts, oy + vy j ts) (p's obstacle_velocity)."""
    blocks = lay.unpack_p(p)
    xs = np.asarray(xs, float)[:, ~inactive_flags(lay, p)]
    ob, vel = blocks["obstacles"], blocks["obstacle_velocity"]
    if not np.any(vel):
        return metrics.position_depths(xs, ob, ref).max(axis=1, initial=0.0)
    out = np.zeros(len(xs))
    for j in range(len(xs)):
        rows = ob.copy()
        rows[:, :2] += vel * (j + 1) * ts
        out[j] = metrics.position_depths(xs[j : j + 1], rows, ref).max(initial=0.0)
    return out


def find_runs(paths: Sequence[str | Path]) -> list[Path]:
    """Run folders from paths: a folder holding log.json, or a campaign folder (its kept logs,
    logs/*/log.json). Raises FileNotFoundError naming a path with neither."""
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if (p / LOG_NAME).is_file():
            found.append(p)
            continue
        kept = sorted(q.parent for q in (p / "logs").glob(f"*/{LOG_NAME}"))
        if not kept:
            raise FileNotFoundError(
                f"{raw}: no {LOG_NAME} and no logs/*/{LOG_NAME} (a folder written by "
                "cnmpc-gen simulate, or a campaign folder)"
            )
        found.extend(kept)
    return found


def verdict_tolerance(spec: ProblemSpec, tolerance: float | None = None) -> float:
    """The verdict's threshold: ``tolerance``, or the problem's infeasibility tolerance."""
    tol = spec.solver.infeasibility_tolerance if tolerance is None else float(tolerance)
    if not tol > 0:
        raise ValueError(f"tolerance must be > 0, got {tol}")
    return tol


def _check_every(every: int) -> None:
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")


def audit_log(
    log: SimLog,
    every: int = 1,
    tolerance: float | None = None,
    progress: Progress | None = None,
) -> list[AuditStep]:
    """Audit steps 0, every, 2 every, ... of ``log`` (see the module docstring).

    IPOPT is warm-started from its previous answer shifted by ``every`` steps (hover first), as
    an MPC controller would run it. ``tolerance``: the verdict's threshold (default the log's
    ``solver.infeasibility_tolerance``). Raises ValueError for adaptive margins or a bad
    ``every``."""
    _check_every(every)
    spec = log.spec()
    if spec.separation.recovery is not None:
        raise ValueError(
            "separation.recovery: adaptive margins plan per pair with sets the exact solver "
            "does not model; audit a flight with fixed or soft margins"
        )
    tol = verdict_tolerance(spec, tolerance)
    lay = Layout.from_spec(spec)
    ref = IpoptReference(spec, tol=1e-6)
    ps = log.parameters(lay)
    na, n = spec.agents, spec.horizon.N
    hover = np.clip(spec.u_ref, spec.inputs.min, spec.inputs.max)
    z = np.tile(hover, n * na)
    shift = min(every, n) * 3 * na
    ts = spec.horizon.ts
    out = []
    ks = range(0, log.steps, every)
    flags = inactive_flags(lay, ps[0]) if ps else np.zeros(na, bool)
    for c, k in enumerate(ks):
        now = inactive_flags(lay, ps[k])
        z = hover_agents(z, lay, now != flags, hover)  # an agent that left or joined: hover
        flags = now
        r = ref.solve(ps[k], z)
        per_j, rate = plan_violations(spec, ref, ps[k], r.z)
        exact = max(float(per_j.max(initial=0.0)), rate)
        late = max(float(per_j[FIXED_STATES:].max(initial=0.0)), rate)
        own = float("nan")
        if log.predictions is not None and np.all(np.isfinite(log.predictions[k])):
            own = float(
                _position_violations(log.predictions[k], ps[k], lay, ts, ref).max(initial=0.0)
            )
        # Only positions are logged: compare those, and keep the exact plan's rate excess.
        beaten = bool(np.isfinite(own) and own < float(per_j.max(initial=0.0)) - _BEATEN)
        out.append(
            AuditStep(
                k=k,
                status=str(log.exit_status[k]),
                exact_violation=exact,
                exact_violation_late=late,
                exact_status=r.status,
                exact_ms=r.solve_time_ms,
                plan_violation=own,
                infeasible=(max(own, rate) if beaten else exact) > tol,
                exact_beaten=beaten,
            )
        )
        z = np.concatenate([r.z[shift:], np.tile(r.z[-3 * na :], min(every, n))])
        if progress is not None:
            progress(c + 1, len(ks))
    return out


def _share(n: int, total: int) -> float:
    return n / total if total else float("nan")


def _status_order(status: str) -> tuple[int, str]:
    """The solver's statuses in code order, then any other (NoAnswer) by name."""
    return (EXIT_STATUSES.index(status), "") if status in EXIT_STATUSES else (99, status)


def audit_summary(steps: list[AuditStep], tolerance: float) -> dict[str, Any]:
    """Pooled counts: exit status x verdict, the share of each verdict's steps whose status
    agrees with it (:data:`AGREES`), and the shares the report quotes."""
    total = len(steps)
    table = Counter((s.status, s.infeasible) for s in steps)
    feas = [s for s in steps if not s.infeasible]
    failed = [s for s in feas if s.status != CONVERGED]
    infeas = [s for s in steps if s.infeasible]
    fixed_only = [s for s in infeas if s.exact_violation_late <= tolerance]
    converged_infeasible = [s for s in infeas if s.status == CONVERGED]
    excess = [
        s.plan_violation - s.exact_violation
        for s in infeas
        if np.isfinite(s.plan_violation) and s.status != CONVERGED
    ]
    return {
        "steps": total,
        "tolerance": tolerance,
        "table": {
            status: {
                "feasible": table.get((status, False), 0),
                "infeasible": table.get((status, True), 0),
            }
            for status in sorted({s.status for s in steps}, key=_status_order)
        },
        "agreement": {
            "feasible": _share(sum(s.status in AGREES[False] for s in feas), len(feas)),
            "infeasible": _share(sum(s.status in AGREES[True] for s in infeas), len(infeas)),
        },
        "infeasible_share": _share(len(infeas), total),
        "infeasible_fixed_only_share": _share(len(fixed_only), total),
        "failed_on_feasible_share": _share(len(failed), total),
        "failed_on_feasible_of_feasible": _share(len(failed), len(feas)),
        "converged_on_infeasible": len(converged_infeasible),
        "exact_beaten": sum(s.exact_beaten for s in steps),
        "exact_not_solved": sum(
            s.exact_status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level") for s in steps
        ),
        "plan_excess_on_infeasible_median": float(np.median(excess)) if excess else float("nan"),
        "plan_excess_on_infeasible_max": float(np.max(excess)) if excess else float("nan"),
        "worst_exact_violation": max((s.exact_violation for s in steps), default=0.0),
    }


def _pct(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{100 * v:.1f} %"


def _mm(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{1e3 * v:.1f} mm"


def format_audit(s: dict[str, Any], title: str) -> str:
    """The report (markdown) of :func:`audit_summary`."""
    lines = [
        f"# Audit: {title}",
        "",
        f"{s['steps']} steps re-solved by IPOPT at the flight's own states and planning sets; "
        f"*infeasible* = the exact plan violates them by more than {s['tolerance']:g} "
        "(the exact optimum does not meet them either).",
        "",
        "| exit status | feasible OCP | infeasible OCP |",
        "|---|---|---|",
    ]
    for status, row in s["table"].items():
        lines.append(f"| {status} | {row['feasible']} | {row['infeasible']} |")
    agree = s["agreement"]
    lines += [
        f"| agreeing with the verdict | {_pct(agree['feasible'])} | {_pct(agree['infeasible'])} |",
        "",
        "Agreeing: Converged on a feasible OCP; Infeasible or ConvergedUnreachable on an "
        "infeasible one (the share of that column's steps).",
        "",
        f"- Infeasible steps: {_pct(s['infeasible_share'])} "
        f"({_pct(s['infeasible_fixed_only_share'])} of all steps with the violation only at "
        f"j <= {FIXED_STATES}, which no input can move).",
        f"- Not Converged on a feasible OCP (solver failures, a wrong Infeasible included): "
        f"{_pct(s['failed_on_feasible_share'])} of all steps, "
        f"{_pct(s['failed_on_feasible_of_feasible'])} of the feasible ones.",
        f"- Converged although the exact plan is infeasible: {s['converged_on_infeasible']}.",
        f"- On infeasible steps not Converged, the flight's plan violates the planning sets by "
        f"{_mm(s['plan_excess_on_infeasible_median'])} more than the exact plan (median; "
        f"largest {_mm(s['plan_excess_on_infeasible_max'])}; separation and obstacles, only "
        "when the log has predictions).",
        f"- Worst exact violation: {_mm(s['worst_exact_violation'])}. IPOPT did not report "
        f"success on {s['exact_not_solved']} steps; on {s['exact_beaten']} the flight's own "
        "plan violated less than IPOPT's (a worse local minimum; the verdict then takes the "
        "flight's plan).",
        "",
    ]
    return "\n".join(lines)


def write_audit(
    steps: list[AuditStep], summary: dict[str, Any], out_dir: str | Path, title: str
) -> tuple[Path, Path]:
    """Write ``audit.json`` (steps and summary) and ``audit.md`` into out_dir, atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = {"summary": summary, "steps": [asdict(s) for s in steps]}
    paths = []
    for name, text in (
        (AUDIT_JSON, json.dumps(json_ready(data), allow_nan=False) + "\n"),
        (AUDIT_MD, format_audit(summary, title)),
    ):
        path = out / name
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        paths.append(path)
    return paths[0], paths[1]


@dataclass(frozen=True)
class RunAudit:
    """The audit of one run folder, with the files written into it."""

    run: Path
    steps: list[AuditStep]
    summary: dict[str, Any]  #: :func:`audit_summary` of its steps
    json_path: Path
    md_path: Path


@dataclass(frozen=True)
class PooledAudit:
    """The audit of several runs: each run's, and their steps pooled into one summary."""

    runs: list[RunAudit]
    title: str  #: the run folder when there is one, else "<n> flights, pooled"
    summary: dict[str, Any]

    def report(self) -> str:
        """The pooled report (markdown, :func:`format_audit`)."""
        return format_audit(self.summary, self.title)


def audit_runs(
    paths: Sequence[str | Path],
    every: int = 1,
    tolerance: float | None = None,
    audit_bar: AuditBar | None = None,
    written: Callable[[RunAudit], None] | None = None,
) -> PooledAudit:
    """Audit every run of ``paths`` (:func:`find_runs`) one after the other, write its
    audit.json and audit.md into its folder (``written`` is called after each), and pool
    all steps. The pooled verdict threshold is ``tolerance``, else the last run's own
    infeasibility tolerance. Raises FileNotFoundError for a path without logs, ValueError
    as :func:`audit_log` does or when ``paths`` is empty."""
    _check_every(every)
    runs = find_runs(paths)
    if not runs:
        raise ValueError("audit: no run folders given")
    done: list[RunAudit] = []
    tol = 0.0
    for run in runs:
        log = SimLog.load(run)
        with (audit_bar or no_bar)(run, len(range(0, log.steps, every))) as progress:
            steps = audit_log(log, every, tolerance, progress)
        tol = verdict_tolerance(log.spec(), tolerance)
        summary = audit_summary(steps, tol)
        json_path, md_path = write_audit(steps, summary, run, str(run))
        done.append(RunAudit(run, steps, summary, json_path, md_path))
        if written is not None:
            written(done[-1])
    title = str(runs[0]) if len(runs) == 1 else f"{len(runs)} flights, pooled"
    pooled = [s for r in done for s in r.steps]
    return PooledAudit(done, title, audit_summary(pooled, tol))


def load_audit(path: str | Path) -> list[AuditStep]:
    """The steps of an ``audit.json`` (the file or its folder), as :func:`audit_log` returned
    them (null back to NaN)."""
    p = Path(path)
    if p.is_dir():
        p = p / AUDIT_JSON
    rows: list[dict[str, Any]] = json.loads(p.read_text())["steps"]
    nan = float("nan")
    fixed: list[dict[str, Any]] = [{k: nan if v is None else v for k, v in r.items()} for r in rows]
    return [AuditStep(**r) for r in fixed]
