"""The `cnmpc-gen` command line (click): the whole user interface of cnmpc-gen.

Every message, progress bar and exit code lives here; the library (codegen/) returns values and
raises the typed errors of :mod:`codegen.errors`, which :class:`Cli` maps to exit codes in one
place: bad input (problem file, override, argument, missing file) -> 2, a failed build -> 3.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import click

from codegen import __version__
from codegen.errors import BuildError, ProblemFileError, TransportUnavailable
from codegen.experiments import BENCH_SCENARIOS
from codegen.runtime.client import FallbackExhaustedError
from codegen.sim.controllers import BOTH, CONTROLLERS

if TYPE_CHECKING:
    from codegen.backend.build import BuildResult
    from codegen.experiments.audit import RunAudit
    from codegen.experiments.bench import BenchCase
    from codegen.experiments.runs import RunResult

EXIT_BAD_INPUT = 2
EXIT_BUILD_FAILED = 3
EXIT_FLIGHT_FAILED = 4


# --------------------------------------------------------------------------- errors


class CliError(click.ClickException):
    """A failure reported as ``error: message`` (plus details) with this class's exit code."""

    exit_code = 1

    def __init__(self, message: str, details: str = ""):
        super().__init__(message)
        self.details = details

    def show(self, file: IO[Any] | None = None) -> None:
        click.echo(f"error: {self.format_message()}", err=True)
        if self.details:
            click.echo(self.details.rstrip(), err=True)


class BadInput(CliError):
    """Something the user gave is wrong: exit 2."""

    exit_code = EXIT_BAD_INPUT


class InvalidProblem(BadInput):
    """A problem file with issues: one ``file:line: key.path: message`` line each."""

    def show(self, file: IO[Any] | None = None) -> None:
        click.echo(self.format_message(), err=True)


class BuildFailed(CliError):
    """The build (or the solver it produced) cannot be used: exit 3."""

    exit_code = EXIT_BUILD_FAILED


class FlightFailed(CliError):
    """A closed loop could not continue (the solver stayed unreachable past the fallback
    plan): exit 4."""

    exit_code = EXIT_FLIGHT_FAILED


class Cli(click.Group):
    """The command group; maps the library's errors to :class:`CliError` exit codes."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except ProblemFileError as e:
            raise InvalidProblem(str(e)) from e
        except BuildError as e:
            install = getattr(e, "install", None)
            details = "\n".join(filter(None, [e.details, *(install or [])]))
            raise BuildFailed(str(e), details) from e
        except TransportUnavailable as e:
            raise BuildFailed(str(e)) from e
        except FallbackExhaustedError as e:
            raise FlightFailed(str(e)) from e
        except FileNotFoundError as e:
            raise BadInput(str(e)) from e
        except ValueError as e:
            raise BadInput(str(e)) from e


# --------------------------------------------------------------------------- helpers


def _load(problem: str, overrides: tuple[str, ...], scenario: str | None = None):
    """The validated spec (with ``--scenario`` applied when given)."""
    from codegen.spec.loader import load_problem

    try:
        spec = load_problem(problem, overrides)
    except OSError as e:
        raise BadInput(f"{problem}: cannot read the problem file: {e.strerror or e}") from e
    if scenario:
        from codegen.spec.scenario_lookup import resolve_scenario

        spec = resolve_scenario(scenario, spec, problem, overrides=list(overrides))
    if spec.separation.soft:
        click.echo(
            "warning: separation.soft_weight (soft margins) is experimental: PANOC can report"
            " Converged before the optimum at the price's steep corner (docs/solver.md,"
            ' "Soft margins")',
            err=True,
        )
    return spec


def _build(spec, out: str | None, force: bool = False, target: str | None = None):
    """Build (or reuse) the crate, printing each stage."""
    from codegen.backend.build import build

    labels = {
        "casadi": "CasADi functions",
        "cgen": "C generation",
        "render": "render crate",
        "cargo": "cargo build --release",
        "cached": "up to date (cached)",
    }

    def progress(stage: str, secs: float) -> None:
        click.echo(f"  {labels.get(stage, stage):<24} {secs:7.2f} s")

    return build(spec, Path(out) if out else None, force=force, target=target, progress=progress)


@contextlib.contextmanager
def _step_bar(label: str, steps: int) -> Iterator[Callable[[int, int, float, float], None]]:
    """A click progress bar over closed-loop steps, as the loop's ``progress`` callback."""
    with click.progressbar(length=steps, label=label, file=sys.stderr, show_pos=True) as bar:

        def advance(step: int, total: int, sim_t: float, solve_ms: float) -> None:
            bar.update(1)

        yield advance


OVERRIDES = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a key of the problem file (dotted path), e.g. --set agents=9.",
)


@click.group(cls=Cli, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cnmpc-gen")
def main() -> None:
    """cnmpc-gen: fast centralized NMPC for several MAVs, from a YAML problem to a Rust solver."""


# --------------------------------------------------------------------------- build


@main.command("build")
@click.argument("problem", type=click.Path(dir_okay=False))
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False),
    default=None,
    help="Crate folder (default generated/<name>_<agents>).",
)
@OVERRIDES
@click.option("--force", is_flag=True, help="Rebuild even when the crate is up to date.")
@click.option(
    "--target",
    default=None,
    metavar="TRIPLE",
    help="Rust target triple for a cross-build (e.g. aarch64-unknown-linux-gnu).",
)
def build_cmd(
    problem: str, out: str | None, overrides: tuple[str, ...], force: bool, target: str | None
) -> None:
    """Validate PROBLEM, generate C with CasADi, render the Rust crate and build it."""
    t0 = time.perf_counter()
    spec = _load(problem, overrides)
    click.echo(f"  {'validate':<24} {time.perf_counter() - t0:7.2f} s")
    res = _build(spec, out, force, target)
    m = res.manifest.data
    click.echo(f"crate: {res.crate_dir}")
    click.echo(
        f"  agents {m['agents']}, horizon {m['horizon']}, n_z {m['n_z']}, n_p {m['n_p']}, "
        f"n_f {m['n_f']}, C {m['c_size_bytes'] / 1024:.1f} kB"
    )
    for name, rel in sorted(m["binaries"].items()):
        click.echo(f"  {name}: {res.crate_dir / rel}")


# --------------------------------------------------------------------------- validate


@main.command("validate")
@click.argument("problem", type=click.Path(dir_okay=False))
@OVERRIDES
@click.option(
    "--scenario",
    default=None,
    metavar="NAME|FILE|FAMILY:SEED",
    help="Scenario replacing the problem's (as for simulate).",
)
def validate_cmd(problem: str, overrides: tuple[str, ...], scenario: str | None) -> None:
    """Validate PROBLEM and print the resolved spec (every default filled in) as JSON."""
    import json

    click.echo(json.dumps(_load(problem, overrides, scenario).to_dict(), indent=2))


@main.command("keys")
@click.option(
    "--write-docs",
    "write_docs",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="MD",
    help="Rewrite the generated key table inside MD (its markers).",
)
def keys_cmd(write_docs: str | None) -> None:
    """Print the problem-file key table (Markdown), generated from the one schema."""
    from codegen.spec.loader import rewrite_docs, schema_markdown

    if write_docs is None:
        click.echo(schema_markdown())
        return
    try:
        path = rewrite_docs(write_docs)
    except OSError as e:
        raise BadInput(f"{write_docs}: {e.strerror or e}") from e
    click.echo(f"rewrote the key table in {path}")


# --------------------------------------------------------------------------- solve


@main.command("solve")
@click.argument("problem", type=click.Path(dir_okay=False))
@OVERRIDES
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False),
    default=None,
    help="Crate folder (default generated/<name>_<agents>).",
)
@click.option(
    "--at",
    "at",
    type=float,
    default=None,
    help="Scenario time (s) whose start and reference to solve at; default: the "
    "state near the first obstacle.",
)
def solve_cmd(problem: str, overrides: tuple[str, ...], out: str | None, at: float | None) -> None:
    """Build PROBLEM if needed and solve it once at a scenario state, printing the report."""
    from codegen.experiments.runs import solve_snapshot

    spec = _load(problem, overrides)
    res = _build(spec, out)
    snap = solve_snapshot(spec, res.crate_dir, at)
    cold, warm = snap.cold, snap.warm
    click.echo(f"solved at {snap.where}")
    for label, r in (("cold", cold), ("warm", warm)):
        click.echo(
            f"  {label}: {r.exit_status}, outer {r.num_outer_iterations}, inner "
            f"{r.num_inner_iterations}, {r.solve_time_ms:.3f} ms, cost {r.cost:.4f}, "
            f"||F||_inf {r.f_inf_norm:.2e}"
        )
    click.echo("  first inputs (T, phi_ref, theta_ref) per agent:")
    for i, u in enumerate(cold.u0):
        click.echo(f"    agent {i}: {u[0]:8.4f} {u[1]:8.4f} {u[2]:8.4f}")


# --------------------------------------------------------------------------- simulate


@main.command("simulate")
@click.argument("problem", type=click.Path(dir_okay=False))
@OVERRIDES
@click.option(
    "--scenario",
    default=None,
    metavar="NAME|FILE|FAMILY:SEED",
    help="A scenario file, a name from problems/scenarios, or a generated layout "
    "(random:SEED, swap:SEED); default: the problem's own scenario.",
)
@click.option("--steps", type=int, default=None, help="Steps to fly (default: the scenario's).")
@click.option("--seed", type=int, default=None, help="Plant-noise seed (default: the scenario's).")
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False),
    default=None,
    help="Output folder (default runs/<name>_<agents>[_<scenario>][_s<seed>][_<controller>]).",
)
@click.option("--no-plots", is_flag=True, help="Skip the figures.")
@click.option(
    "--transport",
    type=click.Choice(["tcp", "inproc", "stdin"]),
    default="tcp",
    show_default=True,
    help="How to reach the built solver (tcp mirrors deployment).",
)
@click.option(
    "--crate-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Crate folder to build into / use (default generated/<name>_<agents>).",
)
@click.option(
    "--controller",
    type=click.Choice([*CONTROLLERS, BOTH]),
    default="crate",
    show_default=True,
    help="Who flies: the built solver, the exact IPOPT baseline on the same OCP "
    "(true inequality constraints, margins 0), or both with the same noise "
    "(side by side in comparison.md).",
)
@click.option(
    "--baseline-margins",
    is_flag=True,
    help="Give the IPOPT baseline the problem file's margins instead of 0 (separation and"
    " obstacle; with soft margins their hard part and their cost).",
)
@click.option(
    "--plant",
    "plant",
    default=None,
    metavar="model|rotorpy|rotorpy:hummingbird|rotorpy:crazyflie",
    help="What the loop flies (default: the scenario's `plant` key, else the model): the "
    "prediction model, or rotorpy's quadrotor (optional extra cnmpc-gen[rotorpy]; "
    "vehicle hummingbird by default). Sets scenario.plant.name and .vehicle.",
)
@click.option(
    "--log-predictions",
    is_flag=True,
    help="Record every step's predicted trajectories (drawn by the replay).",
)
def simulate_cmd(
    problem: str,
    overrides: tuple[str, ...],
    scenario: str | None,
    steps: int | None,
    seed: int | None,
    out: str | None,
    no_plots: bool,
    transport: str,
    crate_dir: str | None,
    controller: str,
    baseline_margins: bool,
    log_predictions: bool,
    plant: str | None,
) -> None:
    """Fly PROBLEM's scenario in closed loop against the built solver; log, summary, figures."""
    from codegen.experiments.runs import flight_spec, fly, run_folders, write_comparison

    spec = flight_spec(_load(problem, overrides, scenario), plant, problem)  # ValueError: exit 2
    runs = []
    for who, out_dir in run_folders(spec, controller, out, scenario, seed, plant):
        run = fly(
            spec,
            who,
            out_dir,
            transport=transport,
            crate_dir=crate_dir,
            steps=steps,
            seed=seed,
            baseline_margins=baseline_margins,
            plots=not no_plots,
            log_predictions=log_predictions,
            step_bar=_step_bar,
            built=_crate_built,
        )
        _show_run(run)
        runs.append(run)
    if controller == BOTH:
        md, path = write_comparison(*runs)
        click.echo(md)
        click.echo(f"comparison: {path}")


def _crate_built(res: BuildResult, secs: float) -> None:
    click.echo(f"crate: {res.crate_dir} ({'cached' if res.cached else 'built'} in {secs:.1f} s)")


def _show_run(run: RunResult) -> None:
    """Print a flown run: its files and its summary table."""
    from codegen.report.summary import format_table

    if run.replay_path is not None:
        click.echo(f"replay: {run.replay_path}")
    else:
        click.echo(f"replay: skipped ({run.replay_error})", err=True)
    log = run.log
    click.echo(format_table(run.summary))
    click.echo(
        f"simulated {log.steps} steps ({log.t[-1]:.2f} s) in {log.wall_time_s:.1f} s "
        f"wall time, {run.controller} via {log.transport}"
    )
    click.echo(f"log: {run.log_path}")
    click.echo(f"summary: {run.summary_path}")
    for path in run.figures:
        click.echo(f"figure: {path}")


# --------------------------------------------------------------------------- bench


@main.command("bench")
@click.option(
    "--agents",
    "agents",
    default="2-9",
    show_default=True,
    help="Agent counts: a range 2-9 or a list 2,4,6,9.",
)
@click.option("--steps", type=int, default=None, help="Steps per run (default: the scenario's).")
@click.option("--seed", type=int, default=0, show_default=True, help="Plant-noise seed.")
@click.option(
    "--baseline",
    type=click.Choice(["ipopt"]),
    default=None,
    help="Also solve the same states with IPOPT and report the time ratio.",
)
@click.option(
    "--baseline-steps",
    type=int,
    default=60,
    show_default=True,
    help="States per Na given to the baseline.",
)
@click.option(
    "--config",
    "configs",
    multiple=True,
    type=click.Choice(["paper", "default"]),
    help="Configurations to run (default: both).",
)
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False),
    default="runs/bench",
    show_default=True,
    help="Output folder (bench.json, bench.md, plots).",
)
@click.option(
    "--scenario",
    "scenarios",
    multiple=True,
    type=click.Choice(BENCH_SCENARIOS),
    help="The formation's line (default), the same route as a 2-D grid "
    "(problems/scenarios/grid.yaml), the line 0.7 m apart (line_wide.yaml); repeatable.",
)
@click.option(
    "--threads",
    "threads",
    default=None,
    metavar="LIST",
    help="Fly every case with each of these solver thread counts, e.g. 1,2, one after the "
    "other, and report the speed-up (default: the build's threads).",
)
@click.option("--no-plots", is_flag=True, help="Skip the figures.")
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a key of the problem file in every case, on top of its configuration, "
    "e.g. --set solver.max_gradient_evaluations=150 (the agent counts come from --agents).",
)
def bench_cmd(
    agents: str,
    steps: int | None,
    seed: int,
    baseline: str | None,
    baseline_steps: int,
    configs: tuple[str, ...],
    out: str,
    scenarios: tuple[str, ...],
    threads: str | None,
    no_plots: bool,
    overrides: tuple[str, ...],
) -> None:
    """Reproduce the paper's timing table (formation scenario) for each Na, and beat it."""
    from codegen.experiments.bench import parse_agents, parse_threads, run_bench

    counts: list[int | None] = [None] if threads is None else list(parse_threads(threads))
    res = run_bench(
        parse_agents(agents),
        steps,
        seed,
        baseline,
        Path(out),
        configs,
        baseline_steps,
        plots=not no_plots,
        scenarios=scenarios,
        threads=counts,
        overrides=overrides,
        step_bar=_step_bar,
        row_done=_show_bench_row,
    )
    for u in res.speedups:
        a, b = u["threads"]
        click.echo(
            f"{u['config']}, {u['scenario']} Na={u['agents']}: {a} -> {b} threads "
            f"{u['speedup_mean']:.2f}x (means), {u['speedup_median_step']:.2f}x (median step), "
            f"identical flights: {'yes' if u['identical'] else 'NO'}"
        )
    click.echo(f"results: {res.markdown}")


def _show_bench_row(case: BenchCase, row: dict) -> None:
    t = row["solve_ms"]
    click.echo(
        f"{case.label:8s} Na={case.agents:2d}: mean {t['mean']:.2f} ms, p99 "
        f"{t['p99']:.2f}, max {t['max']:.2f}, sep. viol. "
        f"{row['separation_violation_m']:.4f} m, obst. "
        f"{row['obstacle_penetration_m']:.4f} m"
    )


# --------------------------------------------------------------------------- identify


@main.command("identify")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True))
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False),
    required=True,
    metavar="FILE.yaml",
    help="Write the identified `model:` block (a problem-file fragment) here.",
)
@click.option(
    "--per-agent", is_flag=True, help="Also fit one parameter set per agent (as comments)."
)
@click.option(
    "--figure",
    "figure",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="PNG",
    help="Save predicted (one step ahead) against measured states (needs matplotlib).",
)
@click.option(
    "--g", "g", type=float, default=None, help="Gravity, m/s^2 (default: the log's, else 9.82)."
)
@click.option(
    "--problem",
    "problem",
    type=click.Path(dir_okay=False),
    default=None,
    help="ULogs: resample at this problem's horizon.ts (and its model.g unless --g).",
)
@click.option("--ts", "ts", type=float, default=None, help="ULogs: sample time, s (default 0.05).")
@click.option(
    "--hover-thrust",
    "hover_thrust",
    type=float,
    default=None,
    help="ULogs: normalised hover thrust in (0, 1) (default: the log's "
    "hover_thrust_estimate, else MPC_THR_HOVER).",
)
def identify_cmd(
    logs: tuple[str, ...],
    out: str,
    per_agent: bool,
    figure: str | None,
    g: float | None,
    problem: str | None,
    ts: float | None,
    hover_thrust: float | None,
) -> None:
    """Fit tau_phi, tau_theta, K_phi, K_theta and damping to a flight log: a CSV with header
    t,agent,px,py,pz,vx,vy,vz,phi,theta,T,phi_ref,theta_ref, a simulation's log.json, or
    PX4 ULogs FLIGHT.ulg [FLIGHT2.ulg ...] (one vehicle each; file i is agent i)."""
    from codegen.identify.fit import identify

    if problem is not None:
        spec = _load(problem, ())
        ts = spec.horizon.ts if ts is None else ts
        g = spec.model.g if g is None else g
    # IdentificationError (ValueError): exit 2
    model = identify(list(logs), per_agent=per_agent, g=g, ts=ts, hover_thrust=hover_thrust)
    path = model.write(out)
    click.echo(model.report())
    click.echo(f"model: {path}")
    if figure:
        try:
            click.echo(f"figure: {model.figure(figure)}")
        except ImportError as e:
            raise BadInput(
                f"--figure needs matplotlib: pip install 'cnmpc-gen[plots]' ({e})"
            ) from e


# --------------------------------------------------------------------------- campaign


class FlightsFailed(CliError):
    """Some flights of the campaign failed (their rows say why): exit 1."""

    exit_code = 1


@main.command("campaign")
@click.argument("problem", type=click.Path(dir_okay=False))
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False),
    required=True,
    help="Campaign folder: flights.parquet, report.md, logs/.",
)
@OVERRIDES
@click.option(
    "--scenarios",
    default="problem",
    show_default=True,
    metavar="LIST",
    help="Comma list: 'problem' (the file's own scenario), scenario files or names, "
    "random:A-B / swap:A-B seed ranges (or single seeds).",
)
@click.option(
    "--agents",
    default=None,
    metavar="RANGE|LIST",
    help="Agent counts, e.g. 3-6 or 3,5 (default: the problem's); scenarios with a "
    "fixed agent count ignore it.",
)
@click.option(
    "--seeds",
    default=None,
    metavar="RANGE|LIST",
    help="Plant-noise seeds, e.g. 0-4 (default: the scenario's).",
)
@click.option(
    "--grid",
    "grid",
    multiple=True,
    metavar="KEY=LIST",
    help="A problem-file key and a YAML flow list of its values (repeatable), e.g. "
    "--grid 'separation.margin=[0, 0.05, 0.1]'.",
)
@click.option(
    "--controller",
    type=click.Choice(CONTROLLERS),
    default="crate",
    show_default=True,
    help="The built solver, or the exact IPOPT baseline.",
)
@click.option(
    "--baseline-share",
    type=float,
    default=0.0,
    show_default=True,
    metavar="F",
    help="With --controller crate: also fly the IPOPT baseline on this share of the flights.",
)
@click.option("--steps", type=int, default=None, help="Steps per flight (default: the scenario's).")
@click.option(
    "--workers",
    type=int,
    default=None,
    help="Local worker processes (default: the number of cores).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="tcp://HOST:PORT",
    help="Fly on an existing Dask cluster instead (pip install -e '.[cluster]').",
)
@click.option(
    "--keep-time-limit",
    is_flag=True,
    help="Keep solver.max_time_ms (default: off, so figures do not depend on the machine).",
)
@click.option(
    "--log-predictions",
    is_flag=True,
    help="Also log every step's plans (kept logs get larger; the replay draws them and the "
    "audit compares them with the exact optimum's).",
)
@click.option("--force", is_flag=True, help="Rerun flights already in the table.")
@click.option("--retry-failed", is_flag=True, help="Rerun the failed flights of the table.")
@click.option(
    "--worst",
    type=int,
    default=10,
    show_default=True,
    help="Keep the logs of this many worst flights (and of every failed one).",
)
@click.option(
    "--crates",
    "crates",
    type=click.Path(file_okay=False),
    default=None,
    help="Root of the content-addressed crate folders (default generated/crates).",
)
@click.option("--batch-size", type=int, default=None, help="Flights per task (default: auto).")
@click.option(
    "--report-only", is_flag=True, help="Only rebuild DIR/report.md from DIR/flights.parquet."
)
def campaign_cmd(
    problem: str,
    out: str,
    overrides: tuple[str, ...],
    scenarios: str,
    agents: str | None,
    seeds: str | None,
    grid: tuple[str, ...],
    controller: str,
    baseline_share: float,
    steps: int | None,
    workers: int | None,
    scheduler: str | None,
    keep_time_limit: bool,
    log_predictions: bool,
    force: bool,
    retry_failed: bool,
    worst: int,
    crates: str | None,
    batch_size: int | None,
    report_only: bool,
) -> None:
    """Fly PROBLEM over a matrix of scenarios, agent counts, seeds and settings in parallel."""
    from codegen.experiments.campaign.report import write_report

    if report_only:
        click.echo(f"report: {write_report(out, worst)}")
        return
    from codegen.experiments.campaign.matrix import plan_campaign
    from codegen.experiments.campaign.run import RunOptions, fly_campaign

    camp = plan_campaign(
        problem,
        overrides,
        scenarios,
        agents,
        seeds,
        grid,
        controller,
        baseline_share,
        steps,
        keep_time_limit,
        log_predictions=log_predictions,
    )
    for note in camp.notes:
        click.echo(f"note: {note}", err=True)
    res = fly_campaign(
        camp,
        out,
        workers,
        scheduler,
        crates or None,
        RunOptions(force, retry_failed, worst, batch_size),
        _flights_bar,
        _campaign_crate_built,
    )
    report = write_report(out, worst)
    click.echo(
        f"flew {res.ran} flights ({res.skipped} already in the table) in "
        f"{res.fly_s:.1f} s: {res.flights_per_minute:.0f} flights/min on {res.slots} "
        f"slots, overhead {res.overhead:+.1%} beyond the flights' own time"
    )
    click.echo(f"table: {Path(out) / 'flights.parquet'}")
    click.echo(f"report: {report}")
    if res.failed_in_table:
        raise FlightsFailed(
            f"{res.failed_in_table} of {res.total} flights failed (see "
            f"{report}, section 'Failed flights')"
        )


def _campaign_crate_built(i: int, n: int, crate_dir: Path, secs: float, cached: bool) -> None:
    click.echo(
        f"crate {i}/{n}: {crate_dir} ({'cached' if cached else 'built'} in {secs:.1f} s)",
        err=True,
    )


@contextlib.contextmanager
def _flights_bar(total: int, where: str) -> Iterator[Callable[[int, int, int], None]]:
    """A click progress bar over a campaign's flights (its failures in the label), as the
    campaign's ``advance(done, failed, total)`` callback, after a line naming the executor."""
    click.echo(f"{total} flights on {where}", err=True)
    bar = click.progressbar(
        length=total, label="flights", file=sys.stderr, show_pos=True, show_eta=True
    )
    state = {"done": 0}

    def advance(done: int, failed: int, total: int) -> None:
        if bar.length != total:
            bar.length = total
        bar.label = f"flights ({failed} failed)" if failed else "flights"
        bar.update(done - state["done"])
        state["done"] = done

    with bar:
        yield advance


# --------------------------------------------------------------------------- schema, view


@main.command("schema")
@click.option(
    "--kind",
    type=click.Choice(["problem", "scenario"]),
    default="problem",
    show_default=True,
    help="The schema of a problem file or of a scenario file.",
)
@click.option(
    "--write-dir",
    "write_dir",
    type=click.Path(file_okay=False),
    default=None,
    metavar="DIR",
    help="Write problem.schema.json and scenario.schema.json into DIR "
    "(e.g. problems) instead of printing.",
)
def schema_cmd(kind: str, write_dir: str | None) -> None:
    """Print the JSON Schema of problem files, generated from the one schema table."""
    from codegen.spec.json_schema import schema_text, write_schemas

    if write_dir is None:
        click.echo(schema_text(kind), nl=False)
        return
    try:
        for path in write_schemas(write_dir):
            click.echo(f"wrote {path}")
    except OSError as e:
        raise BadInput(f"{write_dir}: {e.strerror or e}") from e


@main.command("view")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--no-open", is_flag=True, help="Only write RUN_DIR/replay.html.")
def view_cmd(run_dir: str, no_open: bool) -> None:
    """Regenerate RUN_DIR/replay.html (an interactive 3D replay) and open it in a browser."""
    import webbrowser

    from codegen.report.replay import replay_run

    try:
        path = replay_run(run_dir)  # FileNotFoundError: exit 2
    except ImportError as e:
        raise BadInput(str(e)) from e
    click.echo(f"replay: {path}")
    if not no_open:
        webbrowser.open(path.resolve().as_uri())


# --------------------------------------------------------------------------- export


@main.command("export")
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option(
    "--format",
    "fmt",
    default="rosbag2",
    show_default=True,
    metavar="FORMAT",
    help="rosbag2 (a ROS 2 bag; needs pip install 'cnmpc-gen[rosbag]').",
)
@click.option(
    "--storage",
    default="mcap",
    show_default=True,
    metavar="mcap|sqlite3",
    help="The rosbag2 storage plugin.",
)
@click.option(
    "--out",
    "out",
    type=click.Path(),
    default=None,
    help="The bag folder (default RUN_DIR/rosbag2); with several runs, the folder holding "
    "one bag per run, named as its run folder.",
)
def export_cmd(paths: tuple[str, ...], fmt: str, storage: str, out: str | None) -> None:
    """Export flights for Foxglove or RViz: every run folder (log.json) of PATHS, or a
    campaign folder's kept logs, as a ROS 2 bag (docs/simulation.md)."""
    from codegen.experiments.audit import find_runs
    from codegen.report.rosbag import FORMATS, STORAGES, check_choice, export_runs

    check_choice("format", fmt, FORMATS)  # ExportError (ValueError): exit 2
    check_choice("storage", storage, STORAGES)
    for res in export_runs(find_runs(paths), out, fmt, storage):
        click.echo(
            f"bag: {res.bag} ({res.messages} messages on {res.topics} topics, {res.seconds:.1f} s)"
        )


# --------------------------------------------------------------------------- audit


@main.command("audit")
@click.argument("paths", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option(
    "--every",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Audit every K-th step (IPOPT costs 0.1-1 s per step at Na <= 9, about 70 s at 25).",
)
@click.option(
    "--tolerance",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Violation above which a step's OCP is infeasible "
    "(default: the flight's solver.infeasibility_tolerance).",
)
def audit_cmd(paths: tuple[str, ...], every: int, tolerance: float | None) -> None:
    """Tell solver failures from infeasible problems: re-solve the steps of flights with the
    exact optimum (IPOPT) at their own states and planning sets.

    PATHS are run folders (log.json) or campaign folders (their kept logs). Writes audit.md and
    audit.json into each run folder and prints the table of exit status against verdict,
    pooled over all PATHS."""
    from codegen.experiments.audit import audit_runs

    pooled = audit_runs(paths, every, tolerance, _audit_bar, _audit_written)  # exit 2 on bad input
    click.echo(pooled.report(), nl=False)


@contextlib.contextmanager
def _audit_bar(run: Path, steps: int) -> Iterator[Callable[[int, int], None]]:
    """A click progress bar over one run's audited steps, as the audit's progress callback."""
    with click.progressbar(length=steps, label=f"audit {run}", file=sys.stderr) as bar:
        yield lambda i, n: bar.update(1)


def _audit_written(run: RunAudit) -> None:
    click.echo(f"audit: {run.md_path}", err=True)


# --------------------------------------------------------------------------- serve


@main.command("serve")
@click.argument("crate_dir", type=click.Path(file_okay=False))
@click.option("--ip", default=None, help="Address to bind (default: the build's, 127.0.0.1).")
@click.option("--port", type=int, default=None, help="Port; 0 = any free (default: the build's).")
@click.option("--token", default=None, help="Require this token (or set CNMPC_SERVER_TOKEN).")
def serve_cmd(crate_dir: str, ip: str | None, port: int | None, token: str | None) -> None:
    """Run CRATE_DIR's TCP server in the foreground (Ctrl-C stops it)."""
    from codegen.runtime.client import server_command
    from codegen.runtime.serve import serve

    raise SystemExit(serve(*server_command(crate_dir, ip, port, token)))


if __name__ == "__main__":
    main()
