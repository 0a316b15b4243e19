"""`cnmpc-gen bench`: the paper's timing experiment (formation scenario, Na agents), reproduced.

For every configuration (`paper`: the paper's solver settings; `default`: the shipped problem
file's settings) and every Na, the crate is built (cached), the formation scenario is flown in
closed loop over TCP without a time limit (so maxima are honest; steps over Ts are counted), and
solve times, iterations and violations (recomputed in NumPy from the log) are tabulated.
`--baseline ipopt` solves the same OCP at the same states with IPOPT (warm-started from its own
shifted previous solution) and reports the time ratio.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from codegen.backend.build import build
from codegen.experiments import BENCH_SCENARIOS, no_bar
from codegen.experiments.runs import StepBar
from codegen.report.summary import summarize
from codegen.runtime.client import CONVERGED, CONVERGED_UNREACHABLE, INFEASIBLE
from codegen.sim.controllers import open_controller
from codegen.sim.log import SimLog
from codegen.sim.loop import Progress, simulate
from codegen.spec import SHIPPED_PROBLEMS
from codegen.spec.layout import Layout
from codegen.spec.loader import load_problem
from codegen.spec.scenario_lookup import resolve_scenario
from codegen.verify.ipopt import IpoptReference

PROBLEM = SHIPPED_PROBLEMS / "formation.yaml"

#: The paper's table (its hardware): Na -> (mean ms, max ms).
PAPER_TABLE = {
    2: (1.19, 11.4),
    3: (2.02, 18.8),
    4: (2.86, 26.7),
    5: (4.43, 29.8),
    6: (5.61, 40.5),
    7: (7.08, 50.0),
    8: (8.49, 51.1),
    9: (9.93, 61.3),
}

#: Overrides per configuration, on top of the problem file.
CONFIGS: dict[str, tuple[str, ...]] = {
    "paper": (
        "solver.method=penalty",
        "solver.scaling=none",
        "solver.max_outer_iterations=4",
        "solver.initial_penalty=10",
        "solver.penalty_update_factor=10",
        "solver.initial_tolerance=null",
        "solver.warm_start_duals=false",
        "solver.unreachable_ratio=null",
        "solver.max_inner_iterations=500",
        "separation.margin=0",
        "obstacles.margin=0",
    ),
    "default": (),
}
DEADLINE_MS = 50.0
#: The benchmark's files: the rows as JSON, the tables as Markdown.
BENCH_JSON, BENCH_MD = "bench.json", "bench.md"


@dataclass(frozen=True)
class BenchCase:
    """One (configuration, scenario, Na, threads) cell of the benchmark; `threads` None: the
    build's default; `overrides`: the user's ``--set KEY=VALUE`` on top of the
    configuration's (every case of a run has the same)."""

    config: str
    agents: int
    scenario: str = "line"
    threads: int | None = None
    overrides: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        """The row group: the configuration, with the scenario unless it is the line and the
        thread count when one is asked for."""
        label = self.config if self.scenario == "line" else f"{self.config}, {self.scenario}"
        if self.threads is not None:
            label += f", {self.threads} thread{'s' if self.threads > 1 else ''}"
        return label

    @property
    def flight(self) -> tuple[str, str, int]:
        """What the flight depends on (not the thread count): its cases fly the same flight."""
        return (self.config, self.scenario, self.agents)


def parse_agents(text: str) -> list[int]:
    """`2-9` or `2,4,6,9` (or a mix: `2-4,9`) -> sorted agent counts; ValueError otherwise."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                out.update(range(lo, hi + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise ValueError(f"--agents: cannot read {part!r} (use 2-9 or 2,4,6,9)") from None
    if not out or min(out) < 2:
        raise ValueError("--agents: at least 2 agents per case")
    return sorted(out)


def parse_threads(text: str) -> list[int]:
    """`1,2` -> [1, 2] (in the given order, no repeats); ValueError naming --threads."""
    out: list[int] = []
    for part in text.split(","):
        try:
            n = int(part.strip())
        except ValueError:
            raise ValueError(f"--threads: cannot read {part.strip()!r} (use e.g. 1,2)") from None
        if not 1 <= n <= 64:
            raise ValueError(f"--threads: {n} is not in 1..64")
        if n not in out:
            out.append(n)
    return out


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, float)
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


def ipopt_baseline(spec, log: SimLog, steps: int) -> dict[str, float]:
    """IPOPT on the first `steps` states of the log, warm-started from its own shifted
    previous solution (as an MPC controller would run it)."""
    lay = Layout.from_spec(spec)
    ref = IpoptReference(spec, tol=1e-6)
    ps = log.parameters(lay)[:steps]
    z = np.tile(np.clip(spec.u_ref, spec.inputs.min, spec.inputs.max), lay.n_z // 3)
    times, ok = [], 0
    for p in ps:
        r = ref.solve(p, z)
        times.append(r.solve_time_ms)
        ok += r.success
        z = np.concatenate([r.z[3 * spec.agents :], r.z[-3 * spec.agents :]])
    return {
        **{f"{k}_ms": v for k, v in _stats(np.array(times)).items()},
        "steps": len(ps),
        "success": ok,
    }


def case_spec(case: BenchCase):
    """The problem one case flies: the formation at Na agents with the case's settings, on the
    line or on the shipped scenario file of that name (``problems/scenarios/grid.yaml``,
    ``line_wide.yaml``)."""
    overrides = [
        f"agents={case.agents}",
        "solver.max_time_ms=null",
        *CONFIGS[case.config],
        *case.overrides,
    ]
    spec = load_problem(PROBLEM, overrides)
    if case.scenario == "line":
        return spec
    return resolve_scenario(case.scenario, spec, PROBLEM, overrides)


def case_steps(case: BenchCase, steps: int | None) -> int:
    """How many closed-loop steps the case flies (``steps``, else the scenario's)."""
    if steps is not None:
        return int(steps)
    spec = case_spec(case)
    return spec.scenario.num_steps(spec.horizon.ts)


def run_case(
    case: BenchCase,
    steps: int | None,
    seed: int,
    crate_root: Path,
    baseline_steps: int,
    progress: Progress | None = None,
) -> dict:
    """Build and fly one case; returns its row of figures."""
    spec = case_spec(case)
    t0 = time.perf_counter()
    res = build(spec, crate_root / f"{case.config}_{case.agents}")
    build_s = time.perf_counter() - t0
    with open_controller(
        spec, "crate", transport="tcp", crate_dir=res.crate_dir, threads=case.threads
    ) as solver:
        log = simulate(spec, res.crate_dir, solver, steps=steps, seed=seed, progress=progress)
    s = summarize(log, spec)
    times = np.asarray(log.solve_time_ms, float)
    row = {
        "config": case.config,
        "scenario": case.scenario,
        "label": case.label,
        "agents": case.agents,
        "threads": case.threads,
        "fingerprint": log.fingerprint(),
        "solve_ms_steps": [float(v) for v in times],
        "steps": log.steps,
        "solve_ms": _stats(times),
        "over_deadline": int(np.sum(times > DEADLINE_MS)),
        "outer": {
            "mean": float(np.mean(log.outer_iterations)),
            "max": int(np.max(log.outer_iterations)),
        },
        "inner": {
            "mean": float(np.mean(log.inner_iterations)),
            "max": int(np.max(log.inner_iterations)),
        },
        # The work per step (machine-independent): gradient evaluations of each solve.
        "grad_evaluations": _work(log.grad_evaluations),
        "separation_violation_m": s["separation"]["shortfall_m"],
        "obstacle_penetration_m": s["obstacles"]["max_penetration_m"],
        # Agents out of the swarm over the whole last 2 s have no tail error (None).
        "final_error_m": max(
            (
                a["mean_error_last_2s_m"]
                for a in s["tracking"]
                if a["mean_error_last_2s_m"] is not None
            ),
            default=None,
        ),
        "build_s": build_s if not res.cached else res.manifest.data["build_seconds"],
        "c_size_bytes": res.manifest.data["c_size_bytes"],
        "exit_status": s["solver"]["exit_status"],
    }
    if case.agents in PAPER_TABLE:
        row["paper_ms"] = dict(zip(("mean", "max"), PAPER_TABLE[case.agents], strict=True))
    if baseline_steps:
        row["ipopt"] = ipopt_baseline(spec, log, baseline_steps)
        row["ipopt"]["ratio_mean"] = row["ipopt"]["mean_ms"] / max(
            float(np.mean(times[: row["ipopt"]["steps"]])), 1e-9
        )
    return row


def _label(row: dict) -> str:
    """A row's group (rows written before scenarios existed: their configuration)."""
    return str(row.get("label", row["config"]))


def _work(grads: np.ndarray | None) -> dict[str, float] | None:
    """Mean and max gradient evaluations per step (None when the solver did not report)."""
    if grads is None or not grads.size:
        return None
    return {"mean": float(np.mean(grads)), "max": int(np.max(grads))}


def _grads(row: dict) -> str:
    """Gradient evaluations per step, mean / max ("-" in rows written before they were)."""
    g = row.get("grad_evaluations")
    return "-" if g is None else f"{g['mean']:.1f} / {g['max']}"


def _status_counts(counts: dict[str, int]) -> str:
    """Steps ending Converged / ConvergedUnreachable / Infeasible / anything else (not
    converged), and the share not converged."""
    c = counts.get(CONVERGED, 0)
    u = counts.get(CONVERGED_UNREACHABLE, 0)
    i = counts.get(INFEASIBLE, 0)
    total = sum(counts.values())
    other = total - c - u - i
    return f"{c} / {u} / {i} / {other} ({other / total if total else 0.0:.1%})"


def to_markdown(rows: Sequence[dict], meta: dict) -> str:
    """The benchmark table(s) as Markdown."""
    lines = [
        f"# cnmpc-gen bench ({meta['date']})",
        "",
        f"Machine: {meta['machine']}. Formation route (line 0.5 m apart; `grid`: the same "
        "route as a 2-D block; `line_wide`: the line 0.7 m apart), "
        f"{meta['seed_text']}; solve times "
        "server-side, no time limit; violations recomputed in NumPy from the log. The "
        "paper's numbers were measured on other hardware.",
        "",
    ]
    if meta.get("overrides"):
        sets = " ".join(f"`--set {o}`" for o in meta["overrides"])
        lines += [f"Every case with {sets} on top of its configuration.", ""]
    for config in dict.fromkeys(_label(r) for r in rows):
        lines += [
            f"## `{config}`",
            "",
            "| Na | mean ms | median | p99 | max | > 50 ms | outer mean/max | inner "
            "mean/max | gradients mean/max | sep. viol. m | obst. pen. m | err. last 2 s m | "
            "paper mean/max ms | IPOPT mean ms (ratio) | build s | C kB | status C / U / I / "
            "other (not converged) |",
            "|" + "---|" * 17,
        ]
        for r in (r for r in rows if _label(r) == config):
            t = r["solve_ms"]
            paper = (
                f"{r['paper_ms']['mean']:.2f} / {r['paper_ms']['max']:.1f}"
                if "paper_ms" in r
                else "-"
            )
            ip = (
                f"{r['ipopt']['mean_ms']:.1f} ({r['ipopt']['ratio_mean']:.0f}x)"
                if "ipopt" in r
                else "-"
            )
            lines.append(
                f"| {r['agents']} | {t['mean']:.2f} | {t['median']:.2f} | {t['p99']:.2f} | "
                f"{t['max']:.2f} | {r['over_deadline']} | {r['outer']['mean']:.2f} / "
                f"{r['outer']['max']} | {r['inner']['mean']:.1f} / {r['inner']['max']} | "
                f"{_grads(r)} | "
                f"{r['separation_violation_m']:.4f} | {r['obstacle_penetration_m']:.4f} | "
                f"{r['final_error_m']:.3f} | {paper} | {ip} | {r['build_s']:.1f} | "
                f"{r['c_size_bytes'] / 1024:.0f} | {_status_counts(r['exit_status'])} |"
            )
        lines.append("")
    lines += thread_table(rows)
    return "\n".join(lines)


def speedups(rows: Sequence[dict]) -> list[dict]:
    """For every flight flown with several thread counts, each count's speed-up against the
    smallest: the ratio of mean solve times (= of the sums) and the median of the per-step
    ratios, and whether the flights were bit-identical (they must be)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r.get("threads") is not None:
            groups.setdefault((r["config"], r.get("scenario", "line"), r["agents"]), []).append(r)
    out = []
    for (config, scenario, agents), rs in groups.items():
        if len(rs) < 2:
            continue
        rs = sorted(rs, key=lambda r: r["threads"])
        base = rs[0]
        t0 = np.asarray(base["solve_ms_steps"], float)
        for r in rs[1:]:
            t = np.asarray(r["solve_ms_steps"], float)
            out.append(
                {
                    "config": config,
                    "scenario": scenario,
                    "agents": agents,
                    "threads": (base["threads"], r["threads"]),
                    "mean_ms": (float(t0.mean()), float(t.mean())),
                    "max_ms": (float(t0.max()), float(t.max())),
                    "speedup_mean": float(t0.mean() / max(t.mean(), 1e-12)),
                    "speedup_median_step": float(np.median(t0 / np.maximum(t, 1e-12))),
                    "identical": base["fingerprint"] == r["fingerprint"],
                }
            )
    return out


def thread_table(rows: Sequence[dict]) -> list[str]:
    """The speed-up table (empty when no flight was flown with several thread counts)."""
    ups = speedups(rows)
    if not ups:
        return []
    lines = [
        "## Threads",
        "",
        "The same flight with each thread count, one after the other (bit-identical flights: "
        "the answers do not depend on the thread count, only the time).",
        "",
        "| configuration | scenario | Na | threads | mean ms | max ms | speed-up (means) | "
        "speed-up (median step) | identical flights |",
        "|" + "---|" * 9,
    ]
    for u in ups:
        a, b = u["threads"]
        lines.append(
            f"| {u['config']} | {u['scenario']} | {u['agents']} | {a} -> {b} | "
            f"{u['mean_ms'][0]:.2f} -> {u['mean_ms'][1]:.2f} | "
            f"{u['max_ms'][0]:.1f} -> {u['max_ms'][1]:.1f} | {u['speedup_mean']:.2f}x | "
            f"{u['speedup_median_step']:.2f}x | {'yes' if u['identical'] else 'NO'} |"
        )
    lines.append("")
    return lines


def _series(rows: Sequence[dict]) -> list[tuple[str, str, list[dict], list[int]]]:
    """(configuration label, line style, its rows, their agent counts), one per line drawn."""
    out = []
    for config, style in zip(
        dict.fromkeys(_label(r) for r in rows), ("-", "--", "-.", ":"), strict=False
    ):
        rs = [r for r in rows if _label(r) == config]
        out.append((config, style, rs, [r["agents"] for r in rs]))
    return out


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_bench(rows: Sequence[dict], out: Path) -> list[Path]:
    """Solve time (mean / p99 / max) and violations vs Na, per configuration."""
    from codegen.report.plots import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for config, style, rs, na in _series(rows):
        for key, marker in (("mean", "o"), ("p99", "s"), ("max", "^")):
            ax.plot(
                na, [r["solve_ms"][key] for r in rs], style, marker=marker, label=f"{config}: {key}"
            )
    pn = sorted(PAPER_TABLE)
    for col, color, marker, what in ((0, "gray", "o", "mean"), (1, "black", "^", "max")):
        ax.plot(
            pn,
            [PAPER_TABLE[n][col] for n in pn],
            ":",
            color=color,
            marker=marker,
            label=f"paper: {what} (other hardware)",
        )
    ax.axhline(DEADLINE_MS, color="red", lw=0.8, label="Ts = 50 ms")
    ax.set_yscale("log")
    ax.set_xlabel("number of agents Na")
    ax.set_ylabel("solve time per MPC step [ms]")
    ax.set_title("Solver time vs number of agents (formation scenario)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    paths = [_save(plt, fig, out / "bench_time.png")]

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for config, style, rs, na in _series(rows):
        for key, marker, what in (
            ("separation_violation_m", "o", "separation"),
            ("obstacle_penetration_m", "s", "obstacle"),
        ):
            ax.plot(na, [r[key] for r in rs], style, marker=marker, label=f"{config}: {what}")
    ax.axhline(0.01, color="red", lw=0.8, label="target 0.01 m")
    ax.set_xlabel("number of agents Na")
    ax.set_ylabel("max violation [m]")
    ax.set_title("Constraint violation vs number of agents (closed loop, plant noise)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    paths.append(_save(plt, fig, out / "bench_violation.png"))
    return paths


def bench_cases(
    configs: Sequence[str],
    agents: Sequence[int],
    scenarios: Sequence[str] = ("line",),
    threads: Sequence[int | None] = (None,),
    overrides: Sequence[str] = (),
) -> list[BenchCase]:
    """Every (configuration, scenario, Na, threads) cell in run order (the thread counts of
    one flight one after the other, so that their speed-up is measured under the same load),
    each with the user's `overrides`; ValueError on an unknown configuration or scenario,
    ProblemFileError (naming the key) on an override the problem file does not take."""
    for config in configs:
        if config not in CONFIGS:
            raise ValueError(f"unknown configuration {config!r} (one of {', '.join(CONFIGS)})")
    for scenario in scenarios:
        if scenario not in BENCH_SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r} (one of {', '.join(BENCH_SCENARIOS)})")
    for o in overrides:
        if o.partition("=")[0].strip() == "agents":
            raise ValueError(f"--set {o}: the benchmark takes the agent counts from --agents")
    cases = [
        BenchCase(config, na, scenario, t, tuple(overrides))
        for config in configs
        for scenario in scenarios
        for na in agents
        for t in threads
    ]
    for case in {c.flight: c for c in cases}.values():
        case_spec(case)  # a bad --set fails here, before anything is built or flown
    return cases


def write_bench(
    rows: Sequence[dict],
    out: Path,
    seed: int,
    steps: int | None,
    plots: bool = True,
    overrides: Sequence[str] = (),
) -> list[Path]:
    """bench.json, bench.md and (optionally) the figures in `out`; returns the paths.
    `overrides`: the run's ``--set`` (recorded in both files)."""
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "seed": seed,
        "seed_text": f"seed {seed}",
        "steps": steps,
        "machine": _machine(),
        "overrides": list(overrides),
    }
    paths = [out / BENCH_JSON, out / BENCH_MD]
    paths[0].write_text(json.dumps({"meta": meta, "rows": list(rows)}, indent=2) + "\n")
    paths[1].write_text(to_markdown(rows, meta) + "\n")
    if plots:
        paths += plot_bench(rows, out)
    return paths


@dataclass(frozen=True)
class BenchRun:
    """A benchmark run: one row per case in run order, the thread speed-ups
    (:func:`speedups`) and the files written (bench.json, bench.md, then the figures)."""

    rows: list[dict]
    speedups: list[dict]
    paths: list[Path]

    @property
    def markdown(self) -> Path:
        """bench.md, the tables."""
        return next(p for p in self.paths if p.name == BENCH_MD)


def run_bench(
    agents: Sequence[int],
    steps: int | None,
    seed: int,
    baseline: str | None,
    out: Path,
    configs: Sequence[str] = (),
    baseline_steps: int = 60,
    crate_root: Path = Path("generated") / "bench",
    plots: bool = True,
    scenarios: Sequence[str] = (),
    threads: Sequence[int | None] = (None,),
    overrides: Sequence[str] = (),
    step_bar: StepBar | None = None,
    row_done: Callable[[BenchCase, dict], None] | None = None,
) -> BenchRun:
    """Fly every case of :func:`bench_cases` (``configs`` empty: all of CONFIGS;
    ``scenarios`` empty: the line) and write the results into ``out`` (:func:`write_bench`).
    Each case flies inside ``step_bar("<label> Na=<agents>", steps)``; ``row_done(case,
    row)`` follows it. ``baseline`` "ipopt": also the IPOPT baseline on ``baseline_steps``
    states per case."""
    cases = bench_cases(
        configs or tuple(CONFIGS), agents, scenarios or ("line",), threads, overrides
    )
    ipopt_steps = baseline_steps if baseline == "ipopt" else 0
    rows = []
    for case in cases:
        label, k = f"{case.label} Na={case.agents}", case_steps(case, steps)
        with (step_bar or no_bar)(label, k) as progress:
            row = run_case(case, steps, seed, crate_root, ipopt_steps, progress)
        if row_done is not None:
            row_done(case, row)
        rows.append(row)
    return BenchRun(rows, speedups(rows), write_bench(rows, out, seed, steps, plots, overrides))


def _machine() -> str:
    """CPU model, core count and Python version of this machine."""
    import os

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count() or 1} cores, Python {platform.python_version()}"
