"""Closed-loop simulation of a problem's scenario, exactly as a controller would run it.

Every Ts the loop sends the measured state, the previous input, the references and the
obstacles (one parameter p, :meth:`codegen.spec.layout.Layout.pack_p`) to the solver, applies the
first input of the answer to the plant and records everything. The plant is the forward-Euler
model of :func:`codegen.symbolic.dynamics.euler_np` plus seeded IID Gaussian noise
(problem.md, "Closed-loop simulation"). The solver keeps its own warm start (the previous
solution shifted by one step).

The loop talks to a client ``Solver`` (codegen.runtime.client) over any transport
(``codegen.runtime.open_solver``): the crate's TCP server (the deployment path, default), its C
ABI in process, or its ``solve-stdin`` binary; every answer is a ``Solution``.
"""

from __future__ import annotations

import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from codegen import __version__
from codegen.backend.manifest import read_manifest
from codegen.runtime import TRANSPORTS, TransportUnavailable, open_solver
from codegen.runtime.client import Solver
from codegen.sim.log import LOG_NAME, SimLog, load
from codegen.spec import SHIPPED_PROBLEMS
from codegen.spec.layout import NU, NX, Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import euler_np

#: progress(step, steps, sim_time_s, last_solve_ms), called after every step.
Progress = Callable[[int, int, float, float], None]


# --------------------------------------------------------------------------- the solver


@contextmanager
def _solver_scope(solver: Solver | str, crate_dir: Path) -> Iterator[Solver]:
    """`solver` itself, or a Solver opened by kind name (and closed at the end)."""
    if not isinstance(solver, str):
        yield solver
        return
    s = open_solver(solver, crate_dir)
    try:
        yield s
    finally:
        s.close()


def _float_or_nan(v: Any) -> float:
    return math.nan if v is None else float(v)


# --------------------------------------------------------------------------- the loop


def effective_spec(spec: ProblemSpec) -> ProblemSpec:
    """The spec the crate must be built from for this run: ``scenario.outer_iterations``
    (when given) replaces ``solver.max_outer_iterations``."""
    sc = spec.scenario
    if sc is not None and sc.outer_iterations is not None:
        return spec.replace(solver__max_outer_iterations=sc.outer_iterations)
    return spec


def noise_std(spec: ProblemSpec) -> np.ndarray:
    """Per-state standard deviation of the plant noise, shape (8,)."""
    n = spec.scenario.noise
    return np.array([n.position] * 3 + [n.velocity] * 3 + [n.attitude] * 2, dtype=float)


def plant_step(x: np.ndarray, u: np.ndarray, spec: ProblemSpec, rng: np.random.Generator,
               std: np.ndarray) -> np.ndarray:
    """x(k+1) = Euler(x(k), u(k)) + w(k), w ~ N(0, diag(std^2)) drawn as (Na, 8) from ``rng``."""
    w = rng.standard_normal(x.shape) * std
    return euler_np(x, u, spec.model, spec.horizon.ts) + w


def _versions(crate_versions: dict) -> dict:
    return {"cnmpc-gen": __version__, "numpy": np.__version__,
            "python": platform.python_version(), **crate_versions}


def simulate(spec: ProblemSpec, crate_dir: str | Path, solver: Solver | str = "tcp",
             steps: int | None = None, seed: int | None = None,
             progress: Progress | None = None) -> SimLog:
    """Fly ``spec.scenario`` in closed loop against the crate built in ``crate_dir``.

    ``solver``: a client ``Solver`` (any transport; it keeps its warm start), or a transport
    kind of ``codegen.runtime.TRANSPORTS`` to open (and close) one.
    ``steps``: controller steps (default: the scenario's duration / Ts); ``seed``: noise seed
    (default: ``scenario.seed``). Raises ValueError when the crate does not fit the spec.
    """
    sc = spec.scenario
    if sc is None:
        raise ValueError(f"problem {spec.name!r} has no scenario section to simulate")
    crate_dir = Path(crate_dir)
    man = read_manifest(crate_dir)
    lay = Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)
    if man.layout != lay:
        raise ValueError(f"{crate_dir} was built for {man.layout}, the problem needs {lay}")
    ts = spec.horizon.ts
    k_max = sc.num_steps(ts) if steps is None else int(steps)
    if k_max < 0:
        raise ValueError(f"steps must be >= 0, got {k_max}")
    seed = sc.seed if seed is None else int(seed)
    rng = np.random.default_rng(seed)
    std = noise_std(spec)
    na = spec.agents

    x = np.zeros((na, NX))
    x[:, :3] = np.asarray(sc.start, float)
    hover = np.array([spec.model.g, 0.0, 0.0])
    u_prev = np.tile(hover, (na, 1))
    obstacles = np.asarray([c.as_param() for c in sc.obstacles], float).reshape(-1, 5)

    xs, us, refs = [x.copy()], [], []
    solve_ms, rt_ms, outer, inner, f_inf, status = [], [], [], [], [], []
    t_wall = time.perf_counter()
    with _solver_scope(solver, crate_dir) as sv:
        for k in range(k_max):
            x_ref = np.zeros((na, NX))
            x_ref[:, :3] = np.asarray(sc.reference_at(k * ts), float)
            p = lay.pack_p(x, u_prev, x_ref, obstacles)
            t0 = time.perf_counter()
            r = sv.solve_raw(p)
            rt_ms.append((time.perf_counter() - t0) * 1e3)
            z = np.asarray(r.solution, dtype=float).reshape(-1)
            u = lay.z_to_inputs(z)[0] if z.size == lay.n_z else np.full((na, NU), np.nan)
            if not np.all(np.isfinite(u)):  # a failed solve: hold the previous input
                u = u_prev.copy()
            x = plant_step(x, u, spec, rng, std)
            u_prev = u
            xs.append(x.copy())
            us.append(u.copy())
            refs.append(x_ref)
            solve_ms.append(r.solve_time_ms)
            outer.append(int(r.num_outer_iterations))
            inner.append(int(r.num_inner_iterations))
            f_inf.append(_float_or_nan(r.f_inf_norm))
            status.append(r.exit_status)
            if progress is not None:
                progress(k + 1, k_max, (k + 1) * ts, r.solve_time_ms)
        name = getattr(sv.transport, "name", type(sv.transport).__name__)
    wall = time.perf_counter() - t_wall
    return SimLog(
        t=np.arange(k_max + 1) * ts,
        x=np.stack(xs),
        u=np.asarray(us, float).reshape(k_max, na, NU),
        x_ref=np.asarray(refs, float).reshape(k_max, na, NX),
        u_prev0=np.tile(hover, (na, 1)),
        obstacles=obstacles,
        solve_time_ms=np.asarray(solve_ms, float),
        roundtrip_ms=np.asarray(rt_ms, float),
        outer_iterations=np.asarray(outer, int),
        inner_iterations=np.asarray(inner, int),
        f_inf=np.asarray(f_inf, float),
        exit_status=status,
        problem=spec.to_dict(),
        scenario=sc.to_dict(),
        seed=seed,
        transport=str(name),
        versions=_versions(man.data.get("versions", {})),
        crate={"crate_dir": str(crate_dir), "problem_hash": man.problem_hash,
               "solver": man.data.get("solver", {})},
        wall_time_s=wall,
    )


# --------------------------------------------------------------------------- command


class ProgressBar:
    """One self-overwriting stderr line: step, simulated time, last solve time.

    Quiet when stderr is not a terminal or the environment variable CI is ``true``.
    """

    def __init__(self, label: str = "simulate", stream: Any = None, enabled: bool | None = None):
        self.stream = stream or sys.stderr
        if enabled is None:
            ci = os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")
            enabled = bool(getattr(self.stream, "isatty", lambda: False)()) and not ci
        self.enabled = enabled
        self.label = label
        self._last = 0.0

    def __call__(self, step: int, steps: int, t: float, solve_ms: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if step < steps and now - self._last < 0.1:
            return
        self._last = now
        width = 30
        done = int(width * step / max(steps, 1))
        bar = "#" * done + "-" * (width - done)
        self.stream.write(f"\r{self.label} [{bar}] step {step}/{steps}  t = {t:6.2f} s  "
                          f"solve {solve_ms:6.2f} ms ")
        if step >= steps:
            self.stream.write("\n")
        self.stream.flush()


def resolve_scenario(name_or_file: str, problem_file: str | Path) -> Path:
    """``--scenario NAME|FILE``: an existing file, else ``scenarios/NAME.yaml`` next to the
    problem file, else the shipped ``problems/scenarios/NAME.yaml``."""
    p = Path(name_or_file)
    if p.is_file():
        return p
    stem = name_or_file if name_or_file.endswith((".yaml", ".yml")) else f"{name_or_file}.yaml"
    candidates = [Path(problem_file).parent / "scenarios" / stem,
                  SHIPPED_PROBLEMS / "scenarios" / stem]
    for c in candidates:
        if c.is_file():
            return c
    tried = ", ".join(str(c) for c in candidates)
    raise FileNotFoundError(f"scenario {name_or_file!r}: no such file (tried {name_or_file}, "
                            f"{tried})")


def default_out_dir(spec: ProblemSpec) -> Path:
    """runs/<name>_<agents>."""
    return Path("runs") / f"{spec.name}_{spec.agents}"


def simulate_command(problem: str | Path, overrides: Sequence[str] = (),
                     scenario: str | None = None, steps: int | None = None,
                     seed: int | None = None, out: str | Path | None = None,
                     plots: bool = True, transport: str = "tcp",
                     crate_dir: str | Path | None = None,
                     echo: Callable[[str], None] = print) -> int:
    """``cnmpc-gen simulate``: build (cached), fly the scenario, write log, summary, figures.

    Returns the process exit status (0). Raises ProblemFileError / BuildError / ValueError /
    FileNotFoundError / TransportUnavailable for the CLI to report.
    """
    from codegen.backend.build import build, default_crate_dir
    from codegen.sim.summary import format_table, summarize, write_summary
    from codegen.spec.loader import load_problem

    scen_file = resolve_scenario(scenario, problem) if scenario else None
    spec = effective_spec(load_problem(problem, list(overrides), scen_file))
    if spec.scenario is None:
        raise ValueError(f"{problem}: no scenario section (add one or pass --scenario)")
    cdir = Path(crate_dir) if crate_dir else default_crate_dir(spec)
    t0 = time.perf_counter()
    res = build(spec, cdir)
    echo(f"crate: {res.crate_dir} ({'cached' if res.cached else 'built'} in "
         f"{time.perf_counter() - t0:.1f} s)")
    sv = open_solver(transport, res.crate_dir)
    bar = ProgressBar(f"{spec.name} ({sv.transport.name})")
    try:
        log = simulate(spec, res.crate_dir, sv, steps=steps, seed=seed, progress=bar)
    finally:
        sv.close()
    out_dir = Path(out) if out else default_out_dir(spec)
    log_path = log.save(out_dir)
    summ = summarize(log, spec)
    md = write_summary(summ, out_dir)
    echo(format_table(summ))
    echo(f"simulated {log.steps} steps ({log.t[-1]:.2f} s) in {log.wall_time_s:.1f} s wall "
         f"time, transport {log.transport}")
    echo(f"log: {log_path}")
    echo(f"summary: {md}")
    if plots:
        from codegen.sim.plots import plot_all

        for path in plot_all(log, spec, out_dir):
            echo(f"figure: {path}")
    return 0


__all__ = ["LOG_NAME", "TRANSPORTS", "ProgressBar", "SimLog", "TransportUnavailable",
           "default_out_dir", "effective_spec", "load", "noise_std", "plant_step",
           "resolve_scenario", "simulate", "simulate_command"]
