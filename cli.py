"""The `cnmpc-gen` command line (click)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from codegen import __version__

EXIT_BAD_INPUT = 2
EXIT_BUILD_FAILED = 3


def _load(problem: str, overrides: tuple[str, ...]):
    """Validated spec, or exit 2 with `file:line: key.path: message` lines."""
    from codegen.spec.loader import ProblemFileError, load_problem

    try:
        return load_problem(problem, overrides)
    except ProblemFileError as e:
        click.echo(str(e), err=True)
        sys.exit(EXIT_BAD_INPUT)
    except OSError as e:
        click.echo(f"{problem}: cannot read the problem file: {e.strerror or e}", err=True)
        sys.exit(EXIT_BAD_INPUT)


def _build(spec, out: str | None, force: bool, target: str | None = None, quiet: bool = False):
    """Build (or reuse) the crate, printing each stage; exit 3 with cargo's output on failure."""
    from codegen.backend.build import BuildError, build

    labels = {"casadi": "CasADi functions", "cgen": "C generation", "render": "render crate",
              "cargo": "cargo build --release", "cached": "up to date (cached)"}

    def progress(stage: str, secs: float) -> None:
        if not quiet:
            click.echo(f"  {labels.get(stage, stage):<24} {secs:7.2f} s")

    try:
        return build(spec, Path(out) if out else None, force=force, target=target,
                     progress=progress)
    except BuildError as e:
        click.echo(f"error: {e}", err=True)
        if e.details:
            click.echo(e.details, err=True)
        sys.exit(EXIT_BUILD_FAILED)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cnmpc-gen")
def main() -> None:
    """cnmpc-gen: fast centralized NMPC for several MAVs, from a YAML problem to a Rust solver."""


@main.command("build")
@click.argument("problem", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Crate folder (default generated/<name>_<agents>).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a key of the problem file (dotted path), e.g. --set agents=9.")
@click.option("--force", is_flag=True, help="Rebuild even when the crate is up to date.")
@click.option("--target", default=None, metavar="TRIPLE",
              help="Rust target triple for a cross-build (e.g. aarch64-unknown-linux-gnu).")
def build_cmd(problem: str, out: str | None, overrides: tuple[str, ...], force: bool,
              target: str | None) -> None:
    """Validate PROBLEM, generate C with CasADi, render the Rust crate and build it."""
    t0 = time.perf_counter()
    spec = _load(problem, overrides)
    click.echo(f"  {'validate':<24} {time.perf_counter() - t0:7.2f} s")
    res = _build(spec, out, force, target)
    m = res.manifest.data
    click.echo(f"crate: {res.crate_dir}")
    click.echo(f"  agents {m['agents']}, horizon {m['horizon']}, n_z {m['n_z']}, n_p {m['n_p']}, "
               f"n_f {m['n_f']}, C {m['c_size_bytes'] / 1024:.1f} kB")
    for name, rel in sorted(m["binaries"].items()):
        click.echo(f"  {name}: {res.crate_dir / rel}")


@main.command("solve")
@click.argument("problem", type=click.Path(dir_okay=False))
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a key of the problem file (dotted path).")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Crate folder (default generated/<name>_<agents>).")
@click.option("--at", "at", type=float, default=None,
              help="Scenario time (s) whose start and reference to solve at; default: the "
                   "state near the first obstacle.")
def solve_cmd(problem: str, overrides: tuple[str, ...], out: str | None, at: float | None) -> None:
    """Build PROBLEM if needed and solve it once at a scenario state, printing the report."""
    from codegen.runtime.stdin import StdinSolver
    from codegen.sim.snapshot import demo_parameter

    spec = _load(problem, overrides)
    res = _build(spec, out, force=False)
    p, where = demo_parameter(spec, at)
    with StdinSolver(res.crate_dir) as s:
        cold = s.solve(p, cold=True)
        warm = s.solve(p)
    click.echo(f"solved at {where}")
    for label, r in (("cold", cold), ("warm", warm)):
        click.echo(f"  {label}: {r.exit_status}, outer {r.outer_iterations}, inner "
                   f"{r.inner_iterations}, {r.solve_time_ms:.3f} ms, cost {r.cost:.4f}, "
                   f"||F||_inf {r.f_inf:.2e}")
    u0 = cold.first_inputs()
    click.echo("  first inputs (T, phi_ref, theta_ref) per agent:")
    for i, u in enumerate(u0):
        click.echo(f"    agent {i}: {u[0]:8.4f} {u[1]:8.4f} {u[2]:8.4f}")


@main.command("simulate")
@click.argument("problem", type=click.Path(dir_okay=False))
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a key of the problem file (dotted path).")
@click.option("--scenario", default=None, metavar="NAME|FILE",
              help="Scenario file, or a name from problems/scenarios (default: the problem's).")
@click.option("--steps", type=int, default=None, help="Steps to fly (default: the scenario's).")
@click.option("--seed", type=int, default=None, help="Plant-noise seed (default: the scenario's).")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Output folder (default runs/<name>_<agents>).")
@click.option("--no-plots", is_flag=True, help="Skip the figures.")
@click.option("--transport", type=click.Choice(["tcp", "inproc", "stdin"]), default="tcp",
              show_default=True, help="How to reach the solver (tcp mirrors deployment).")
def simulate_cmd(problem: str, overrides: tuple[str, ...], scenario: str | None,
                 steps: int | None, seed: int | None, out: str | None, no_plots: bool,
                 transport: str) -> None:
    """Fly PROBLEM's scenario in closed loop against the built solver; log, summary, figures."""
    from codegen.backend.build import BuildError
    from codegen.sim.loop import TransportUnavailable, simulate_command
    from codegen.spec.loader import ProblemFileError

    try:
        sys.exit(simulate_command(problem, overrides, scenario, steps, seed, out,
                                  plots=not no_plots, transport=transport, echo=click.echo))
    except ProblemFileError as e:
        click.echo(str(e), err=True)
        sys.exit(EXIT_BAD_INPUT)
    except (FileNotFoundError, ValueError) as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    except BuildError as e:
        click.echo(f"error: {e}\n{e.details}", err=True)
        sys.exit(EXIT_BUILD_FAILED)
    except TransportUnavailable as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(EXIT_BUILD_FAILED)


@main.command("bench")
@click.option("--agents", "agents", default="2-9", show_default=True,
              help="Agent counts: a range 2-9 or a list 2,4,6,9.")
@click.option("--steps", type=int, default=None, help="Steps per run (default: the scenario's).")
@click.option("--seed", type=int, default=0, show_default=True, help="Plant-noise seed.")
@click.option("--baseline", type=click.Choice(["ipopt"]), default=None,
              help="Also solve the same states with IPOPT and report the time ratio.")
@click.option("--baseline-steps", type=int, default=60, show_default=True,
              help="States per Na given to the baseline.")
@click.option("--config", "configs", multiple=True, type=click.Choice(["paper", "default"]),
              help="Configurations to run (default: both).")
@click.option("--out", "out", type=click.Path(file_okay=False), default="runs/bench",
              show_default=True, help="Output folder (bench.json, bench.md, plots).")
@click.option("--no-plots", is_flag=True, help="Skip the figures.")
def bench_cmd(agents: str, steps: int | None, seed: int, baseline: str | None,
              baseline_steps: int, configs: tuple[str, ...], out: str, no_plots: bool) -> None:
    """Reproduce the paper's timing table (formation scenario) for each Na, and beat it."""
    from codegen.backend.build import BuildError
    from codegen.sim.bench import parse_agents, run_bench
    from codegen.sim.loop import ProgressBar

    try:
        counts = parse_agents(agents)
    except ValueError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    try:
        run_bench(counts, steps, seed, baseline, Path(out), configs or ("paper", "default"),
                  baseline_steps=baseline_steps, plots=not no_plots, echo=click.echo,
                  progress_factory=lambda label: ProgressBar(label))
    except BuildError as e:
        click.echo(f"error: {e}\n{e.details}", err=True)
        sys.exit(EXIT_BUILD_FAILED)
    click.echo(f"results: {Path(out) / 'bench.md'}")


@main.command("serve")
@click.argument("crate_dir", type=click.Path(file_okay=False))
@click.option("--ip", default=None, help="Address to bind (default: the build's, 127.0.0.1).")
@click.option("--port", type=int, default=None, help="Port; 0 = any free (default: the build's).")
@click.option("--token", default=None, help="Require this token (or set CNMPC_SERVER_TOKEN).")
def serve_cmd(crate_dir: str, ip: str | None, port: int | None, token: str | None) -> None:
    """Run CRATE_DIR's TCP server in the foreground (Ctrl-C stops it)."""
    from codegen.runtime.serve import serve

    try:
        sys.exit(serve(crate_dir, ip, port, token))
    except FileNotFoundError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(EXIT_BAD_INPUT)


if __name__ == "__main__":
    main()
