"""Closed-loop simulation of a problem's scenario, exactly as a controller would run it.

Every Ts the loop sends the measured state, the previous input, the references and the
obstacles (one parameter p, :meth:`codegen.spec.layout.Layout.pack_p`) to the solver, applies the
first input of the answer to the plant and records everything. The plant is a
:class:`codegen.sim.plants.Plant` (``scenario.plant``, docs/plant.md): by default the
forward-Euler model of :func:`codegen.symbolic.dynamics.euler_np` plus seeded IID Gaussian
noise (docs/model.md#closed-loop-simulation), or rotorpy's quadrotor. The controller is sent
the plant's *measured* state (the seam where an estimator goes); the log keeps the true state
too. The solver keeps its own warm start (the previous solution shifted by one step).

The loop talks to a client ``Solver`` (codegen.runtime.client) over any transport
(``codegen.runtime.open_solver``): the crate's TCP server (the deployment path, default), its C
ABI in process, or its ``solve-stdin`` binary; every answer is a ``Solution``.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from codegen import __version__
from codegen.backend.manifest import Manifest
from codegen.runtime import open_solver
from codegen.runtime.client import FallbackExhaustedError, ResilientController, Solver
from codegen.runtime.estimator import DisturbanceEstimator
from codegen.sim.log import SimLog
from codegen.sim.plants import Plant, make_plant, with_plant
from codegen.spec.layout import NO, NU, NX, Layout
from codegen.spec.models import ProblemSpec
from codegen.verify.metrics import predicted_states

#: exit_status of a step on which the solver gave no answer (flown on the fallback plan).
NO_ANSWER = "NoAnswer"
#: progress(step, steps, sim_time_s, last_solve_ms), called after every step.
Progress = Callable[[int, int, float, float], None]


# --------------------------------------------------------------------------- the solver


@contextmanager
def _solver_scope(
    solver: Solver | str, crate_dir: Path | None, threads: int | None = None
) -> Iterator[Solver]:
    """`solver` itself, or a Solver opened by kind name (with `threads`, None: the build's
    default) and closed at the end."""
    if not isinstance(solver, str):
        yield solver
        return
    if crate_dir is None:
        raise ValueError(f"solver {solver!r} needs a crate_dir")
    s = open_solver(solver, crate_dir, **({} if threads is None else {"threads": threads}))
    try:
        yield s
    finally:
        s.close()


def _controller(sv: Solver, lay: Layout, u_prev0: np.ndarray) -> Any:
    """The client's ResilientController on `sv`, its fallback plan seeded with hovering (the
    input before the first step) so that a first step without an answer holds it."""
    ctl = ResilientController(sv)
    ctl.plan.accept(np.tile(u_prev0.reshape(-1), lay.horizon), step=-1)
    return ctl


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


def _versions(crate_versions: dict) -> dict:
    return {
        "cnmpc-gen": __version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        **crate_versions,
    }


def simulate(
    spec: ProblemSpec,
    crate_dir: str | Path | None,
    solver: Solver | str = "tcp",
    steps: int | None = None,
    seed: int | None = None,
    progress: Progress | None = None,
    log_predictions: bool = False,
    plant: Plant | str | None = None,
    threads: int | None = None,
) -> SimLog:
    """Fly ``spec.scenario`` in closed loop against the crate built in ``crate_dir``.

    ``solver``: a client ``Solver`` (any transport; it keeps its warm start), or a transport
    kind of ``codegen.runtime.TRANSPORTS`` to open (and close) one.
    ``steps``: controller steps (default: the scenario's duration / Ts); ``seed``: noise seed
    (default: ``scenario.seed``). ``log_predictions``: also record every step's predicted
    positions (the plan, for the replay). ``plant``: a :class:`codegen.sim.plants.Plant`, a
    ``--plant`` text (``model``, ``rotorpy``, ``rotorpy:VEHICLE``: replaces
    ``scenario.plant``'s name and vehicle) or None (``scenario.plant``). ``threads``: the
    solver's threads when ``solver`` is a kind to open (None: the build's default; the flight
    does not depend on it). Raises ValueError when the crate does not fit the spec.
    """
    if spec.scenario is None:
        raise ValueError(f"problem {spec.name!r} has no scenario section to simulate")
    if isinstance(plant, str):
        spec = with_plant(spec, plant)
    sc = spec.scenario
    assert sc is not None
    if crate_dir is None:  # a controller without a crate (e.g. the exact IPOPT baseline)
        if isinstance(solver, str) or solver.manifest is None:
            raise ValueError("simulate() without crate_dir needs a Solver with a manifest")
        man = Manifest(dict(solver.manifest))
    else:
        crate_dir = Path(crate_dir)
        man = Manifest.load(crate_dir)
    lay = Layout.from_spec(spec)
    if man.layout != lay:
        raise ValueError(f"{crate_dir} was built for {man.layout}, the problem needs {lay}")
    ts = spec.horizon.ts
    k_max = sc.num_steps(ts) if steps is None else int(steps)
    if k_max < 0:
        raise ValueError(f"steps must be >= 0, got {k_max}")
    seed = sc.seed if seed is None else int(seed)
    rng = np.random.default_rng(seed)
    na = spec.agents
    fixed_delay, delay_solve = sc.plant.delay, sc.plant.delay_solve
    if fixed_delay >= ts:
        raise ValueError(f"scenario.plant.delay ({fixed_delay} s) must be < horizon.ts ({ts} s)")
    flown = make_plant(spec, rng) if plant is None or isinstance(plant, str) else plant

    x = np.zeros((na, NX))
    x[:, :3] = np.asarray(sc.start, float)
    flown.reset(x)
    x_meas = flown.measured(rng)
    hover = np.array([spec.model.g, 0.0, 0.0])
    u_prev = np.tile(hover, (na, 1))
    obstacles = np.asarray([c.as_param() for c in sc.obstacles], float).reshape(-1, NO)

    # The disturbance observer (estimator.enabled): updated from each new measurement, its
    # estimate goes into p's disturbance block; without it d = 0 (docs/model.md).
    estimator = DisturbanceEstimator(spec) if spec.estimator.enabled else None
    d_hat = np.zeros((na, 3))
    xs, xms, us, refs, delays, ds = [x.copy()], [x_meas.copy()], [], [], [], []
    solve_ms, rt_ms, outer, inner, f_inf, status, recovered = [], [], [], [], [], [], []
    grads: list[int | None] = []
    preds: list[np.ndarray] = []
    t_wall = time.perf_counter()
    with _solver_scope(solver, crate_dir, threads) as sv:
        ctl = _controller(sv, lay, u_prev)
        for k in range(k_max):
            x_ref = np.zeros((na, NX))
            x_ref[:, :3] = np.asarray(sc.reference_at(k * ts), float)
            p = lay.pack_p(x_meas, u_prev, x_ref, obstacles, d_hat)
            ds.append(d_hat)
            t0 = time.perf_counter()
            try:
                step = ctl.solve_raw(p, step=k)
            except FallbackExhaustedError as e:
                raise FallbackExhaustedError(
                    f"flight stopped at t = {k * ts:.2f} s: {e}", e.step, e.last_good_step, e.cause
                ) from e
            rt_ms.append((time.perf_counter() - t0) * 1e3)
            u = np.asarray(step.u0, dtype=float).reshape(na, NU)
            delay = fixed_delay + (rt_ms[-1] * 1e-3 if delay_solve else 0.0)
            delays.append(min(delay, ts))
            x = flown.step(u, ts, delay)
            x_before, x_meas = x_meas, flown.measured(rng)
            if estimator is not None:
                d_hat = estimator.update(x_before, u, x_meas)
            u_prev = u
            xs.append(x.copy())
            xms.append(x_meas.copy())
            us.append(u.copy())
            refs.append(x_ref)
            r = step.solution
            if log_predictions:
                preds.append(_plan_positions(spec, lay, p, r))
            solve_ms.append(r.solve_time_ms if r is not None else 0.0)
            outer.append(int(r.num_outer_iterations) if r is not None else 0)
            inner.append(int(r.num_inner_iterations) if r is not None else 0)
            grads.append(0 if r is None else r.num_gradient_evaluations)
            f_inf.append(_float_or_nan(r.f_inf_norm if r is not None else None))
            status.append(r.exit_status if r is not None else NO_ANSWER)
            recovered.append(step.recovered)
            if progress is not None:
                progress(k + 1, k_max, (k + 1) * ts, solve_ms[-1])
        name = getattr(sv.transport, "name", type(sv.transport).__name__)
    wall = time.perf_counter() - t_wall
    x_true, x_seen = np.stack(xs), np.stack(xms)
    plant_info = flown.describe()
    if any(delays):
        plant_info["delays_s"] = delays
    return SimLog(
        t=np.arange(k_max + 1) * ts,
        x=x_true,
        u=np.asarray(us, float).reshape(k_max, na, NU),
        x_ref=np.asarray(refs, float).reshape(k_max, na, NX),
        u_prev0=np.tile(hover, (na, 1)),
        obstacles=obstacles,
        solve_time_ms=np.asarray(solve_ms, float),
        roundtrip_ms=np.asarray(rt_ms, float),
        outer_iterations=np.asarray(outer, int),
        inner_iterations=np.asarray(inner, int),
        grad_evaluations=None if None in grads else np.asarray(grads, int),
        f_inf=np.asarray(f_inf, float),
        exit_status=status,
        problem=spec.to_dict(),
        scenario=sc.to_dict(),
        seed=seed,
        transport=str(name),
        versions=_versions(man.data.get("versions", {})),
        crate={
            "crate_dir": None if crate_dir is None else str(crate_dir),
            "problem_hash": man.data.get("problem_hash"),
            "solver": man.data.get("solver", {}),
        },
        wall_time_s=wall,
        recovered=recovered,
        predictions=(
            np.asarray(preds, float).reshape(k_max, spec.horizon.N, na, 3)
            if log_predictions
            else None
        ),
        x_measured=None if np.array_equal(x_seen, x_true) else x_seen,
        plant=plant_info,
        disturbance=None if estimator is None else np.asarray(ds, float).reshape(k_max, na, 3),
    )


def _plan_positions(spec: ProblemSpec, lay: Layout, p: np.ndarray, r: Any) -> np.ndarray:
    """Predicted positions (N, Na, 3) of the plan in answer `r`; NaN without a usable plan."""
    z = None if r is None else np.asarray(r.solution, float).reshape(-1)
    if z is None or z.size != lay.n_z or not np.all(np.isfinite(z)):
        return np.full((spec.horizon.N, spec.agents, 3), np.nan)
    return predicted_states(spec, p, z)[1:, :, :3]


__all__ = ["SimLog", "effective_spec", "simulate"]
