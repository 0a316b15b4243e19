"""One run of ``cnmpc-gen simulate`` from a loaded problem to its folder, and one solve.

It sits with the experiments because it writes the run's reports (codegen.report) after the
flight (codegen.sim): a flight of one.

:func:`fly` builds the crate (for the crate controller), opens the controller
(:func:`codegen.sim.controllers.open_controller`), flies the scenario, saves the log and writes
the summary, the replay and the figures; it returns a :class:`RunResult` with every path. The
caller shows progress through callbacks: this module prints nothing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from codegen.backend.build import BuildResult, build
from codegen.experiments import no_bar
from codegen.report.compare import COMPARISON_MD, comparison_markdown
from codegen.report.summary import summarize, write_summary
from codegen.sim.controllers import BOTH, CONTROLLERS, open_controller
from codegen.sim.log import SimLog, run_dir
from codegen.sim.loop import Progress, effective_spec, simulate
from codegen.sim.plants import with_plant
from codegen.spec.models import ProblemSpec
from codegen.spec.snapshot import snapshot_parameter

#: step_bar(label, steps): a context yielding the loop's progress callback for one flight.
StepBar = Callable[[str, int], AbstractContextManager[Progress | None]]
#: built(result, seconds): called once the crate is built (or found in the cache).
Built = Callable[[BuildResult, float], None]


@dataclass
class RunResult:
    """A flown run: its log and summary, and the files written into ``out_dir``."""

    controller: str
    out_dir: Path
    log: SimLog
    summary: dict[str, Any]
    log_path: Path
    summary_path: Path
    #: the interactive replay; None when it could not be written (``replay_error`` says why)
    replay_path: Path | None = None
    replay_error: str = ""
    figures: list[Path] = field(default_factory=list)


def flight_spec(spec: ProblemSpec, plant: str | None, problem: str) -> ProblemSpec:
    """The spec a run flies: ``scenario.outer_iterations`` applied (:func:`effective_spec`)
    and a ``--plant`` text (or None) applied. ValueError when there is no scenario or the
    plant name is unknown."""
    spec = effective_spec(spec)
    if spec.scenario is None:
        raise ValueError(f"{problem}: no scenario section (add one or pass --scenario)")
    if plant is not None:
        spec = with_plant(spec, plant)
    return spec


def run_folders(
    spec: ProblemSpec,
    controller: str,
    out: str | Path | None,
    scenario: str | None,
    seed: int | None,
    plant: str | None,
) -> list[tuple[str, Path]]:
    """(controller, folder) of every run of one ``simulate``: `controller` into `out` (or
    its default folder, :func:`codegen.sim.log.run_dir`), or with ``both`` the crate then
    the IPOPT baseline into their default folders."""
    if out and controller == BOTH:
        raise ValueError(
            "--out names one folder; with --controller both the runs go to "
            "their default folders (runs/<name>_<agents>[...][_ipopt])"
        )
    return [
        (who, Path(out) if out else run_dir(spec, scenario, seed, who, plant=plant))
        for who in (CONTROLLERS if controller == BOTH else [controller])
    ]


def fly(
    spec: ProblemSpec,
    controller: str,
    out_dir: str | Path,
    *,
    transport: str = "tcp",
    crate_dir: str | Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    baseline_margins: bool = False,
    plots: bool = True,
    log_predictions: bool = False,
    step_bar: StepBar | None = None,
    built: Built | None = None,
) -> RunResult:
    """Fly `spec` (with a scenario: :func:`flight_spec`) by `controller` (``crate``: built
    into `crate_dir`, default generated/<name>_<agents>, reached through `transport`;
    ``ipopt``: the exact baseline, with the problem's margins when `baseline_margins`) and
    write its run folder `out_dir` (:func:`write_run`)."""
    assert spec.scenario is not None
    k = spec.scenario.num_steps(spec.horizon.ts) if steps is None else steps
    cdir: Path | None = None
    if controller == "crate":
        t0 = time.perf_counter()
        res = build(spec, Path(crate_dir) if crate_dir else None)
        if built is not None:
            built(res, time.perf_counter() - t0)
        cdir = res.crate_dir
    label = f"{spec.name} ({transport if controller == 'crate' else 'IPOPT'})"
    with (
        open_controller(
            spec,
            controller,
            transport=transport,
            crate_dir=cdir,
            baseline_margins=baseline_margins,
        ) as solver,
        (step_bar or no_bar)(label, k) as progress,
    ):
        log = simulate(
            spec,
            cdir,
            solver,
            steps=steps,
            seed=seed,
            progress=progress,
            log_predictions=log_predictions,
        )
    return write_run(log, spec, controller, out_dir, plots)


def write_run(
    log: SimLog, spec: ProblemSpec, controller: str, out_dir: str | Path, plots: bool = True
) -> RunResult:
    """Save `log` into `out_dir` with its summary, its replay (skipped when it cannot be
    written) and, with `plots`, its figures (they need matplotlib)."""
    out_dir = Path(out_dir)
    log_path = log.save(out_dir)
    from codegen.report.replay import write_replay

    replay_path, replay_error = None, ""
    try:
        replay_path = write_replay(log, out_dir)
    except ImportError as e:
        replay_error = str(e)
    summ = summarize(log, spec)
    md = write_summary(summ, out_dir)
    figures: list[Path] = []
    if plots:
        from codegen.report.plots import plot_all

        figures = plot_all(log, spec, out_dir)
    return RunResult(
        controller, out_dir, log, summ, log_path, md, replay_path, replay_error, figures
    )


def write_comparison(crate: RunResult, ipopt: RunResult) -> tuple[str, Path]:
    """The side-by-side table of the crate's run and the IPOPT baseline's (Markdown), written
    into the crate's run folder; (text, path)."""
    md = comparison_markdown(crate.summary, ipopt.summary, "cnmpc-gen", "IPOPT (exact)")
    path = crate.out_dir / COMPARISON_MD
    path.write_text(md)
    return md, path


@dataclass(frozen=True)
class SnapshotSolve:
    """``cnmpc-gen solve``: a cold and a warm solve at one demonstration state."""

    where: str  # the state, in words
    cold: Any  # the client's Solution of the cold start
    warm: Any  # of the warm start that follows


def solve_snapshot(spec: ProblemSpec, crate_dir: str | Path, at: float | None) -> SnapshotSolve:
    """Solve once cold and once warm (over stdin) at the state of
    :func:`codegen.spec.snapshot.snapshot_parameter` (`at`: a scenario time, or None)."""
    p, where = snapshot_parameter(spec, at)
    with open_controller(spec, "crate", transport="stdin", crate_dir=crate_dir) as s:
        cold = s.solve_raw(p, cold_start=True)
        warm = s.solve_raw(p)
    return SnapshotSolve(where, cold, warm)


__all__ = [
    "BOTH",
    "RunResult",
    "SnapshotSolve",
    "flight_spec",
    "fly",
    "run_folders",
    "solve_snapshot",
    "write_comparison",
    "write_run",
]
