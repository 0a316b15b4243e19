"""Closed-loop simulation of a problem's scenario, exactly as a controller would run it.

Every Ts the loop sends the measured state, the previous input, the references and the
obstacles (one parameter p, :meth:`codegen.spec.layout.Layout.pack_p`) to the solver, applies the
first input of the answer to the plant and records everything. The plant is the forward-Euler
model of :func:`codegen.symbolic.dynamics.euler_np` plus seeded IID Gaussian noise
(problem.md, "Closed-loop simulation"). The solver keeps its own warm start (the previous
solution shifted by one step).

The loop is transport-agnostic (:class:`Transport`): adapters run the crate's TCP server through
``codegen.runtime.client.Solver`` (the deployment path, default) or its ``solve-stdin`` binary.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from codegen import __version__
from codegen.backend.manifest import read_manifest
from codegen.spec.layout import NU, NX, Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import euler_np

LOG_NAME = "log.json"
TRANSPORTS = ("tcp", "stdin", "inproc")

#: progress(step, steps, sim_time_s, last_solve_ms), called after every step.
Progress = Callable[[int, int, float, float], None]


# --------------------------------------------------------------------------- transports


@dataclass(frozen=True)
class StepResult:
    """What the loop needs from one solve (transport-neutral)."""

    z: np.ndarray
    exit_status: str
    solve_time_ms: float
    outer_iterations: int
    inner_iterations: int
    f_inf: float


class Transport(Protocol):
    """Anything that solves the crate's problem at a parameter p, keeping its warm start."""

    name: str

    def solve(self, p: np.ndarray) -> StepResult: ...

    def close(self) -> None: ...


def _first(obj: Any, *names: str) -> Any:
    for n in names:
        if hasattr(obj, n):
            return getattr(obj, n)
    raise AttributeError(f"{type(obj).__name__} has none of {names}")


def to_step_result(r: Any) -> StepResult:
    """Normalise a solver answer (StdinResult, client Solution, ...) to a StepResult."""
    return StepResult(
        z=np.asarray(_first(r, "z", "solution"), dtype=float).reshape(-1),
        exit_status=str(_first(r, "exit_status")),
        solve_time_ms=float(_first(r, "solve_time_ms")),
        outer_iterations=int(_first(r, "num_outer_iterations", "outer_iterations")),
        inner_iterations=int(_first(r, "num_inner_iterations", "inner_iterations")),
        f_inf=_float_or_nan(_first(r, "f_inf_norm", "f_inf")),
    )


def _float_or_nan(v: Any) -> float:
    return math.nan if v is None else float(v)


class StdinTransport:
    """The crate's ``solve-stdin`` binary (:class:`codegen.runtime.stdin.StdinSolver`)."""

    name = "stdin"

    def __init__(self, crate_dir: Path, no_time_limit: bool = False):
        from codegen.runtime.stdin import StdinSolver

        self._solver = StdinSolver(Path(crate_dir), no_time_limit=no_time_limit)

    def solve(self, p: np.ndarray) -> StepResult:
        return to_step_result(self._solver.solve(p))

    def close(self) -> None:
        self._solver.close()


class TcpTransport:
    """The crate's TCP server, started and driven by ``codegen.runtime.client.Solver`` (deployment):
    one persistent connection, the server's own warm start."""

    name = "tcp"

    def __init__(self, crate_dir: Path):
        try:
            from codegen.runtime.client import Solver  # lazy: optional at import time
        except ImportError as e:
            raise TransportUnavailable(
                "the TCP transport needs the client module codegen.runtime.client, which could "
                f"not be imported ({e}); use the stdin transport (--transport stdin)") from e
        self._client: Any = Solver.start(Path(crate_dir))

    def solve(self, p: np.ndarray) -> StepResult:
        return to_step_result(self._client.solve_raw(np.asarray(p, float)))

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()


class InprocTransport(TcpTransport):
    """The crate's C ABI in this process (``codegen.runtime.inproc.InProcessSolver``); no server."""

    name = "inproc"

    def __init__(self, crate_dir: Path):
        try:
            from codegen.runtime.inproc import InProcessSolver
        except ImportError as e:
            raise TransportUnavailable(f"the inproc transport is not available ({e})") from e
        self._client = InProcessSolver(Path(crate_dir))


class TransportUnavailable(RuntimeError):
    """The requested transport cannot be used here (e.g. the TCP client is missing)."""


def open_transport(name: str, crate_dir: Path) -> Transport:
    """A new transport by name: ``tcp`` (server + client), ``stdin`` (solve-stdin) or
    ``inproc`` (C ABI through ctypes)."""
    if name == "tcp":
        return TcpTransport(crate_dir)
    if name == "stdin":
        return StdinTransport(crate_dir)
    if name == "inproc":
        return InprocTransport(crate_dir)
    raise ValueError(f"unknown transport {name!r} (one of: {', '.join(TRANSPORTS)})")


@contextmanager
def _transport_scope(transport: Transport | str, crate_dir: Path) -> Iterator[Transport]:
    if not isinstance(transport, str):
        yield transport
        return
    t = open_transport(transport, crate_dir)
    try:
        yield t
    finally:
        t.close()


# --------------------------------------------------------------------------- the log


_ARRAYS = ("t", "x", "u", "x_ref", "u_prev0", "obstacles", "solve_time_ms", "roundtrip_ms",
           "outer_iterations", "inner_iterations", "f_inf")


@dataclass
class SimLog:
    """Everything a closed-loop run produced; K steps, Na agents.

    States are the plant's (measured) states; ``u[k]`` was applied from ``t[k]`` to ``t[k+1]``
    and computed with reference ``x_ref[k]``. ``obstacles`` are the nominal rows
    (ox, oy, oz, r, l) sent to the solver (it adds its planning margin itself).
    """

    t: np.ndarray  # (K+1,) s
    x: np.ndarray  # (K+1, Na, 8)
    u: np.ndarray  # (K, Na, 3)
    x_ref: np.ndarray  # (K, Na, 8)
    u_prev0: np.ndarray  # (Na, 3): u_prev before the first step (hover)
    obstacles: np.ndarray  # (n_obstacles, 5)
    solve_time_ms: np.ndarray  # (K,) as reported by the solver
    roundtrip_ms: np.ndarray  # (K,) wall time of the request, transport included
    outer_iterations: np.ndarray  # (K,)
    inner_iterations: np.ndarray  # (K,)
    f_inf: np.ndarray  # (K,) ||F(z)||_inf at the solution
    exit_status: list[str]  # (K,)
    problem: dict  # ProblemSpec.to_dict() of the spec that ran (scenario included)
    scenario: dict
    seed: int
    transport: str
    versions: dict = field(default_factory=dict)
    crate: dict = field(default_factory=dict)  # crate_dir, problem_hash, solver settings
    wall_time_s: float = 0.0

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def agents(self) -> int:
        return int(self.x.shape[1])

    def spec(self) -> ProblemSpec:
        """The problem that ran, validated again from the stored dict."""
        from codegen.spec.loader import spec_from_dict

        return spec_from_dict(self.problem, "<log>")

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = _json_ready(v.tolist()) if isinstance(v, np.ndarray) else v
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SimLog:
        kw = dict(d)
        k = len(kw["exit_status"])
        shapes = {"obstacles": (-1, 5), "u_prev0": (-1, NU)}
        for name in _ARRAYS:
            arr = np.asarray(kw[name], dtype=float)
            if name in shapes:
                arr = arr.reshape(shapes[name])
            if name in ("outer_iterations", "inner_iterations"):
                arr = arr.astype(int)
            kw[name] = arr
        if k == 0:
            na = kw["u_prev0"].shape[0]
            kw["u"] = kw["u"].reshape(0, na, NU)
            kw["x_ref"] = kw["x_ref"].reshape(0, na, NX)
        return cls(**kw)

    def save(self, out_dir: str | Path) -> Path:
        """Write ``out_dir/log.json`` (created if needed); returns its path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / LOG_NAME
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.to_dict(), allow_nan=False) + "\n")
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> SimLog:
        """Read a log written by :meth:`save` (a log.json file or the folder holding it)."""
        p = Path(path)
        if p.is_dir():
            p = p / LOG_NAME
        return cls.from_dict(json.loads(p.read_text()))


def _json_ready(v: Any) -> Any:
    """Nested lists with non-finite floats replaced by None (strict JSON)."""
    if isinstance(v, list):
        return [_json_ready(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def load(path: str | Path) -> SimLog:
    """:meth:`SimLog.load`."""
    return SimLog.load(path)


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


def simulate(spec: ProblemSpec, crate_dir: str | Path, transport: Transport | str = "tcp",
             steps: int | None = None, seed: int | None = None,
             progress: Progress | None = None) -> SimLog:
    """Fly ``spec.scenario`` in closed loop against the crate built in ``crate_dir``.

    ``transport``: a :class:`Transport`, or ``"tcp"`` / ``"stdin"`` to open (and close) one.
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
    with _transport_scope(transport, crate_dir) as tr:
        for k in range(k_max):
            x_ref = np.zeros((na, NX))
            x_ref[:, :3] = np.asarray(sc.reference_at(k * ts), float)
            p = lay.pack_p(x, u_prev, x_ref, obstacles)
            t0 = time.perf_counter()
            r = tr.solve(p)
            rt_ms.append((time.perf_counter() - t0) * 1e3)
            u = lay.z_to_inputs(r.z)[0] if r.z.size == lay.n_z else np.full((na, NU), np.nan)
            if not np.all(np.isfinite(u)):  # a failed solve: hold the previous input
                u = u_prev.copy()
            x = plant_step(x, u, spec, rng, std)
            u_prev = u
            xs.append(x.copy())
            us.append(u.copy())
            refs.append(x_ref)
            solve_ms.append(r.solve_time_ms)
            outer.append(r.outer_iterations)
            inner.append(r.inner_iterations)
            f_inf.append(r.f_inf)
            status.append(r.exit_status)
            if progress is not None:
                progress(k + 1, k_max, (k + 1) * ts, r.solve_time_ms)
        name = tr.name if hasattr(tr, "name") else type(tr).__name__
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
                  Path(__file__).resolve().parent.parent / "problems" / "scenarios" / stem]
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
    if transport == "tcp":
        try:
            tr: Transport = TcpTransport(res.crate_dir)
        except TransportUnavailable as e:
            echo(f"warning: {e}; falling back to the stdin transport")
            tr = StdinTransport(res.crate_dir)
    else:
        tr = open_transport(transport, res.crate_dir)
    bar = ProgressBar(f"{spec.name} ({tr.name})")
    try:
        log = simulate(spec, res.crate_dir, tr, steps=steps, seed=seed, progress=bar)
    finally:
        tr.close()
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


__all__ = ["LOG_NAME", "TRANSPORTS", "InprocTransport", "ProgressBar", "SimLog",
           "StdinTransport", "StepResult", "TcpTransport", "Transport", "TransportUnavailable",
           "default_out_dir", "effective_spec", "load", "noise_std", "open_transport",
           "plant_step", "resolve_scenario", "simulate", "simulate_command", "to_step_result"]
