"""Two closed-loop runs of the same flight side by side (e.g. the built solver and the exact
IPOPT baseline, same scenario and noise seed): safety, tracking, effort, solver figures."""

from __future__ import annotations

from typing import Any

import numpy as np

from codegen.runtime.client import CONVERGED, INFEASIBLE

COMPARISON_MD = "comparison.md"


def _tails(s: dict[str, Any]) -> list[float]:
    """Every agent's mean position error over the last 2 s, m (not of an agent out of the
    swarm all that time: docs/simulation.md, "Events")."""
    return [
        a["mean_error_last_2s_m"] for a in s["tracking"] if a["mean_error_last_2s_m"] is not None
    ]


def _tail_error(s: dict[str, Any]) -> float | None:
    """Mean over agents of the mean position error over the last 2 s, m."""
    tails = _tails(s)
    return float(np.mean(tails)) if tails else None


def _status_share(s: dict[str, Any], status: str) -> float:
    """The share of the run's steps ending `status` (a run without steps: all Converged)."""
    counts = s["solver"]["exit_status"]
    total = sum(counts.values())
    return counts.get(status, 0) / total if total else float(status == CONVERGED)


def comparison_rows(a: dict[str, Any], b: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(quantity, value of a, value of b) for the summaries `a` and `b` (codegen.report.summary)."""

    def mm(v: float | None) -> str:
        return "-" if v is None else f"{v:.4f}"

    sa, sb = a["separation"], b["separation"]
    oa, ob = a["obstacles"], b["obstacles"]
    return [
        ("min separation m", mm(sa["min_distance_m"]), mm(sb["min_distance_m"])),
        ("separation shortfall m", mm(sa["shortfall_m"]), mm(sb["shortfall_m"])),
        ("obstacle penetration m", mm(oa["max_penetration_m"]), mm(ob["max_penetration_m"])),
        ("min obstacle clearance m", mm(oa["min_clearance_m"]), mm(ob["min_clearance_m"])),
        ("tail error (mean over agents, last 2 s) m", mm(_tail_error(a)), mm(_tail_error(b))),
        (
            "worst agent tail error m",
            mm(max(_tails(a), default=None)),
            mm(max(_tails(b), default=None)),
        ),
        (
            "rate excess rad",
            f"{a['inputs']['rate_excess_rad']:.2e}",
            f"{b['inputs']['rate_excess_rad']:.2e}",
        ),
        (
            "solve time mean / max ms",
            f"{a['solver']['mean_ms']:.2f} / {a['solver']['max_ms']:.2f}",
            f"{b['solver']['mean_ms']:.2f} / {b['solver']['max_ms']:.2f}",
        ),
        *(
            (
                f"steps {status}",
                f"{100 * _status_share(a, status):.1f} %",
                f"{100 * _status_share(b, status):.1f} %",
            )
            for status in (CONVERGED, INFEASIBLE)
        ),
    ]


def tracking_ratio(a: dict[str, Any], b: dict[str, Any]) -> float:
    """a's tail error over b's (the issue's paired tracking figure); inf if b's is 0, NaN
    when either has no agent in the swarm over the last 2 s."""
    ea, eb = _tail_error(a), _tail_error(b)
    if ea is None or eb is None:
        return float("nan")
    return ea / eb if eb > 0 else float("inf")


def comparison_markdown(a: dict[str, Any], b: dict[str, Any], label_a: str, label_b: str) -> str:
    """A Markdown page with the side-by-side table and the tracking ratio."""
    lines = [
        f"# {a['problem']} ({a['agents']} agents, noise seed {a['seed']}): {label_a} vs {label_b}",
        "",
        "Both runs fly the same scenario with the same noise draws; every figure is "
        "recomputed in NumPy from the logs (nominal radii).",
        "",
        f"| quantity | {label_a} | {label_b} |",
        "|---|---|---|",
    ]
    lines += [f"| {q} | {va} | {vb} |" for q, va, vb in comparison_rows(a, b)]
    lines += ["", f"Tracking ratio ({label_a} / {label_b}): {tracking_ratio(a, b):.3f}", ""]
    return "\n".join(lines)
