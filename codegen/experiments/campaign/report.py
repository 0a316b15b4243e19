"""``DIR/report.md`` and its figures, rebuilt from the results table alone.

Figures (``DIR/report/*.png``): CDFs of the minimum separation and of the obstacle clearance
per agent count (one panel per variant), solve-time percentiles per agent count; tables:
counts, violation quantiles, solve times, tracking against the IPOPT baseline where it flew,
the worst flights with the command that replays each, and every failed flight.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from codegen.experiments.campaign import results
from codegen.experiments.campaign.run import FAILURE_NAME, worst_rows
from codegen.report.replay import REPLAY_NAME
from codegen.sim.log import LOG_NAME

REPORT_MD = "report.md"
FIGURES = "report"
QUANTILES = (0.5, 0.9, 0.99, 1.0)


def _finite(vals: list[Any]) -> np.ndarray:
    a = np.asarray([v for v in vals if v is not None], float)
    return a[np.isfinite(a)]


def _mean_share(vals: Any) -> str:
    """The mean of the known shares, as a percentage ("-" when none is known, e.g. a column
    that older rows lack)."""
    a = _finite(list(vals))
    return "-" if a.size == 0 else f"{np.mean(a):.2%}"


def _q(a: np.ndarray, q: float) -> str:
    return "-" if a.size == 0 else f"{np.quantile(a, q):.4f}"


def _groups(rows: list[dict], *cols: str) -> dict[tuple, list[dict]]:
    g: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        g[tuple(r[c] for c in cols)].append(r)
    return dict(sorted(g.items(), key=lambda kv: tuple(str(x) for x in kv[0])))


def _cdf_figure(
    rows: list[dict], column: str, xlabel: str, path: Path, line: float | None
) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = sorted({r["variant"] for r in rows})
    data = {v: _groups([r for r in rows if r["variant"] == v], "agents") for v in variants}
    if not any(_finite([r[column] for r in rs]).size for d in data.values() for rs in d.values()):
        return None
    fig, axes = plt.subplots(1, len(variants), figsize=(5 * len(variants), 3.6), squeeze=False)
    for ax, v in zip(axes[0], variants, strict=True):
        for (na,), rs in data[v].items():
            a = np.sort(_finite([r[column] for r in rs]))
            if a.size:
                ax.step(a, np.arange(1, a.size + 1) / a.size, where="post", label=f"Na={na}")
        if line is not None:
            ax.axvline(line, color="k", ls="--", lw=0.8)
        ax.set_title(v, fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("share of flights")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _solve_figure(rows: list[dict], path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = _groups(rows, "agents")
    if not g:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.6))
    nas = [na for (na,) in g]
    for col, label in (("solve_ms_mean", "mean"), ("solve_ms_p99", "p99"), ("solve_ms_max", "max")):
        ax.plot(
            nas,
            [
                np.median(_finite([r[col] for r in rs]))
                if _finite([r[col] for r in rs]).size
                else np.nan
                for rs in g.values()
            ],
            "o-",
            label=f"{label} (median over flights)",
        )
    ax.plot(
        nas,
        [np.max(_finite([r["solve_ms_max"] for r in rs]), initial=np.nan) for rs in g.values()],
        "k^--",
        label="max over flights",
    )
    ax.set_xlabel("agents")
    ax.set_ylabel("solve time, ms")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _baseline_table(rows: list[dict]) -> list[str]:
    by_key: dict[tuple, dict[str, dict]] = defaultdict(dict)
    for r in rows:
        k = (r["variant_hash"], r["scenario"], r["agents"], r["seed"], r["plant"])
        by_key[k][r["controller"]] = r
    pairs = [(d["crate"], d["ipopt"]) for d in by_key.values() if "crate" in d and "ipopt" in d]
    if not pairs:
        return []
    lines = [
        "## Tracking against the IPOPT baseline",
        "",
        f"{len(pairs)} flights flown by both controllers (same scenario, agents, noise "
        "seed). Differences are cnmpc-gen minus IPOPT.",
        "",
        "| Na | pairs | tail error mean (crate / ipopt, m) | median diff (m) | "
        "min separation (crate / ipopt, m) | solve ms mean (crate / ipopt) |",
        "|---|---|---|---|---|---|",
    ]
    g: dict[int, list[tuple[dict, dict]]] = defaultdict(list)
    for c, i in pairs:
        g[c["agents"]].append((c, i))
    for na, ps in sorted(g.items()):
        ce = _finite([c["tail_error_mean_m"] for c, _ in ps])
        ie = _finite([i["tail_error_mean_m"] for _, i in ps])
        diff = _finite(
            [
                c["tail_error_mean_m"] - i["tail_error_mean_m"]
                for c, i in ps
                if c["tail_error_mean_m"] is not None and i["tail_error_mean_m"] is not None
            ]
        )
        cs = _finite([c["min_separation_m"] for c, _ in ps])
        is_ = _finite([i["min_separation_m"] for _, i in ps])
        ct = _finite([c["solve_ms_mean"] for c, _ in ps])
        it = _finite([i["solve_ms_mean"] for _, i in ps])

        def m(a: np.ndarray, f: str = ".4f") -> str:
            return f"{np.mean(a):{f}}" if a.size else "-"

        lines.append(
            f"| {na} | {len(ps)} | {m(ce)} / {m(ie)} | "
            f"{np.median(diff) if diff.size else float('nan'):+.4f} | "
            f"{np.min(cs) if cs.size else float('nan'):.3f} / "
            f"{np.min(is_) if is_.size else float('nan'):.3f} | "
            f"{m(ct, '.2f')} / {m(it, '.2f')} |"
        )
    return [*lines, ""]


def _counts_section(
    rows: list[dict], ok: list[dict], failed: list[dict], out_dir: Path
) -> list[str]:
    """The title and the table of flights per variant, controller and agent count."""
    problems = sorted({r["problem"] for r in rows})
    lines = [
        f"# Campaign report: {', '.join(problems) or 'no flights'}",
        "",
        f"{len(rows)} flights in the table ({out_dir / results.FLIGHTS}): {len(ok)} ok, "
        f"{len(failed)} failed. Figures are recomputed in NumPy from each flight's log; "
        "distances in metres with nominal radii (no margins).",
        "",
        "| variant | controller | Na | flights | failed | scenarios | seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    for (v, c, na), rs in _groups(rows, "variant", "controller", "agents").items():
        lines.append(
            f"| {v} | {c} | {na} | {len(rs)} | "
            f"{sum(r['status'] != 'ok' for r in rs)} | "
            f"{len({r['scenario'] for r in rs})} | {len({r['seed'] for r in rs})} |"
        )
    return lines


def _safety_section(ok: list[dict], figs: Path) -> list[str]:
    """The CDF figures of separation and clearance, and the violation quantiles."""
    lines = ["", "## Safety", ""]
    r_s = sorted({r["r_safety_m"] for r in ok if r["r_safety_m"] is not None})
    for col, label, fname, line in (
        (
            "min_separation_m",
            "min horizontal separation (m)",
            "cdf_separation.png",
            r_s[0] if len(r_s) == 1 else None,
        ),
        ("min_obstacle_clearance_m", "min obstacle clearance (m)", "cdf_clearance.png", 0.0),
    ):
        p = _cdf_figure(ok, col, label, figs / fname, line)
        if p is not None:
            lines += [f"![CDF of the {label}]({FIGURES}/{fname})", ""]
    lines += [
        "Violation quantiles over the flights (0 = no violation; separation: r_safety "
        "minus the smallest horizontal distance of a pair within the half-height; "
        "obstacles: deepest penetration).",
        "",
        "| variant | controller | Na | flights | sep. violated | sep. p50 / p90 / p99 / "
        "max (m) | obst. violated | obst. p50 / p90 / p99 / max (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (v, c, na), rs in _groups(ok, "variant", "controller", "agents").items():
        sv = _finite([r["max_separation_violation_m"] for r in rs])
        ov = _finite([r["max_obstacle_penetration_m"] for r in rs])
        lines.append(
            f"| {v} | {c} | {na} | {len(rs)} | {int(np.sum(sv > 0))} | "
            + " / ".join(_q(sv, q) for q in QUANTILES)
            + f" | {int(np.sum(ov > 0))} | "
            + " / ".join(_q(ov, q) for q in QUANTILES)
            + " |"
        )
    return lines


def _solve_section(ok: list[dict], figs: Path) -> list[str]:
    """The solve-time figure (the crate's flights when there are any) and table."""
    lines = ["", "## Solve times", ""]
    crate_ok = [r for r in ok if r["controller"] == "crate"] or ok
    if _solve_figure(crate_ok, figs / "solve_times.png") is not None:
        lines += [f"![solve-time percentiles per Na]({FIGURES}/solve_times.png)", ""]
    lines += [
        "Per flight: the mean, p99 and max of its solve times; here their percentiles "
        "over the flights. Not converged: the mean share of steps whose status is not usable "
        "(neither Converged, ConvergedUnreachable nor Infeasible); unreachable, infeasible: "
        "of steps ending ConvergedUnreachable (terms fixed by the state left violated), "
        "Infeasible (no plan meets the planning constraints from the state; the "
        "least-violating one is flown).",
        "",
        "| variant | controller | Na | mean: p50 / p99 (ms) | p99: p50 / p99 (ms) | "
        "max: p50 / max (ms) | steps over deadline | not converged | unreachable | "
        "infeasible | recovered steps |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (v, c, na), rs in _groups(ok, "variant", "controller", "agents").items():
        mean, p99, mx = (
            _finite([r[k] for r in rs]) for k in ("solve_ms_mean", "solve_ms_p99", "solve_ms_max")
        )
        lines.append(
            f"| {v} | {c} | {na} | {_q(mean, 0.5)} / {_q(mean, 0.99)} | "
            f"{_q(p99, 0.5)} / {_q(p99, 0.99)} | {_q(mx, 0.5)} / {_q(mx, 1.0)} | "
            f"{sum(r['steps_over_deadline'] or 0 for r in rs)} | "
            f"{_mean_share(r['not_converged_share'] for r in rs)} | "
            f"{_mean_share(r['unreachable_share'] for r in rs)} | "
            f"{_mean_share(r.get('infeasible_share') for r in rs)} | "
            f"{sum(r['recovered_steps'] or 0 for r in rs)} |"
        )
    return lines


def _worst_section(rows: list[dict], out_dir: Path, worst: int) -> list[str]:
    """The worst flights, with links to their kept logs and replays, and their commands."""
    lines = [
        f"## The {worst} worst flights",
        "",
        "Ranked by the safety margin: the smaller of (min separation - r_safety) and the "
        "min obstacle clearance (negative = violated), then the tail error. Each command "
        "replays the flight exactly (no time limit, same noise seed).",
        "",
        "| # | flight | variant | margin (m) | min sep. (m) | clearance (m) | "
        "tail err. max (m) | log |",
        "|---|---|---|---|---|---|---|---|",
    ]
    worst_list = worst_rows(rows, worst)
    for i, r in enumerate(worst_list, 1):
        log = out_dir / results.LOGS / r["flight_id"] / LOG_NAME
        link = f"[log]({results.LOGS}/{r['flight_id']}/{LOG_NAME})" if log.is_file() else "-"
        if (log.parent / REPLAY_NAME).is_file():
            link += f", [replay]({results.LOGS}/{r['flight_id']}/{REPLAY_NAME})"
        lines.append(
            f"| {i} | {r['scenario']}, Na {r['agents']}, seed {r['seed']}, "
            f"{r['controller']} | {r['variant']} | {_f(r['safety_margin_m'])} | "
            f"{_f(r['min_separation_m'])} | {_f(r['min_obstacle_clearance_m'])} | "
            f"{_f(r['tail_error_max_m'])} | {link} |"
        )
    lines += [""]
    for i, r in enumerate(worst_list, 1):
        lines += [f"{i}. `{r['flight_id']}`:", "", "   ```bash", f"   {r['replay']}", "   ```", ""]
    return lines


def _failed_section(failed: list[dict]) -> list[str]:
    """Every failed flight with its error and the command that replays it."""
    if not failed:
        return []
    lines = [
        "## Failed flights",
        "",
        f"{len(failed)} flights could not complete; each has "
        f"`{results.LOGS}/<flight>/{FAILURE_NAME}` (row and traceback).",
        "",
    ]
    for r in sorted(failed, key=lambda r: r["flight_id"]):
        lines += [
            f"- `{r['flight_id']}`: {r['error']}",
            "",
            "  ```bash",
            f"  {r['replay']}",
            "  ```",
            "",
        ]
    return lines


def report_markdown(rows: list[dict], out_dir: Path, worst: int = 10) -> str:
    """The report's Markdown (figures written into ``out_dir/report/``)."""
    figs = out_dir / FIGURES
    figs.mkdir(parents=True, exist_ok=True)
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    lines = [
        *_counts_section(rows, ok, failed, out_dir),
        *_safety_section(ok, figs),
        *_solve_section(ok, figs),
        "",
        *_baseline_table(ok),
        *_worst_section(rows, out_dir, worst),
        *_failed_section(failed),
    ]
    return "\n".join(lines).rstrip() + "\n"


def _f(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def write_report(out_dir: str | Path, worst: int = 10) -> Path:
    """Rebuild ``out_dir/report.md`` (and its figures) from the table alone."""
    out_dir = Path(out_dir)
    if not results.flights_dir(out_dir).is_dir():
        raise FileNotFoundError(f"{out_dir}: no {results.FLIGHTS} (run the campaign first)")
    md = report_markdown(results.read_rows(out_dir), out_dir, worst)
    path = out_dir / REPORT_MD
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(md)
    tmp.replace(path)
    return path


__all__ = ["FIGURES", "REPORT_MD", "report_markdown", "write_report"]
