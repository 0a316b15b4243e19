"""Closed-loop simulation of a problem's scenario, exactly as a controller would run it.

Every Ts the loop sends the measured state, the previous input, the references and the
obstacles (one parameter p, :meth:`codegen.spec.layout.Layout.pack_p`) to the solver, applies the
first input of the answer to the plant and records the step (:class:`codegen.sim.log.StepRecorder`,
which builds the log). The plant is a
:class:`codegen.sim.plants.Plant` (``scenario.plant``, docs/plant.md): by default the
forward-Euler model of :func:`codegen.symbolic.dynamics.euler_np` plus seeded IID Gaussian
noise (docs/model.md#closed-loop-simulation), or rotorpy's quadrotor. The controller is sent
the plant's *measured* state (the seam where an estimator goes); the log keeps the true state
too. The solver keeps its own warm start (the previous solution shifted by one step).

The loop talks to a client ``Solver`` (codegen.runtime.client) opened by
:func:`codegen.sim.controllers.open_controller`: the crate over any transport (its TCP server,
the deployment path and default; its C ABI in process; its ``solve-stdin`` binary) or the exact
IPOPT baseline; every answer is a ``Solution``.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from codegen import __version__
from codegen.backend.manifest import Manifest
from codegen.runtime.client import NO_ANSWER, FallbackExhaustedError, ResilientController, Solver
from codegen.runtime.estimator import DisturbanceEstimator
from codegen.sim.controllers import open_controller
from codegen.sim.log import SimLog, StepRecorder
from codegen.sim.plants import Plant, make_plant, with_plant
from codegen.sim.world import ObstacleWorld, Roster, reference_window, sent_rows
from codegen.spec.layout import ND, NU, NX, Layout
from codegen.spec.models import ProblemSpec, ScenarioSpec
from codegen.verify.metrics import predicted_states

#: progress(step, steps, sim_time_s, last_solve_ms), called after every step.
Progress = Callable[[int, int, float, float], None]


# --------------------------------------------------------------------------- the solver


@contextmanager
def _solver_scope(
    spec: ProblemSpec, solver: Solver | str, crate_dir: Path | None, threads: int | None = None
) -> Iterator[Solver]:
    """`solver` itself, or the crate's Solver opened through transport `solver` (with
    `threads`, None: the build's default) and closed at the end."""
    if not isinstance(solver, str):
        yield solver
        return
    if crate_dir is None:
        raise ValueError(f"solver {solver!r} needs a crate_dir")
    s = open_controller(spec, "crate", transport=solver, crate_dir=crate_dir, threads=threads)
    try:
        yield s
    finally:
        s.close()


def _controller(sv: Solver, lay: Layout, u_prev0: np.ndarray) -> Any:
    """The client's ResilientController on `sv`, its fallback plan seeded with hovering (the
    input before the first step) so that a first step without an answer holds it. Answers
    come without multipliers: the loop never reads them (the solver carries its own), and at
    scale they are most of an answer's bytes (docs/performance.md, "Past the paper")."""
    ctl = ResilientController(sv, multipliers=False)
    ctl.plan.accept(np.tile(u_prev0.reshape(-1), lay.horizon), step=-1)
    return ctl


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


@dataclass
class _Flight:
    """The loop's state between steps: what is fixed for the flight, and what step k left
    (measured state, previous input, disturbance estimate) for step k + 1."""

    spec: ProblemSpec
    scenario: ScenarioSpec
    layout: Layout
    manifest: Manifest
    crate_dir: Path | None
    steps: int
    seed: int
    rng: np.random.Generator
    plant: Plant
    estimator: DisturbanceEstimator | None
    obstacles: np.ndarray  # (n, 5) nominal rows at the start
    world: ObstacleWorld  # the obstacles' true motion (codegen.sim.world)
    roster: Roster  # who is in the swarm (the scenario's events)
    x_true: np.ndarray  # (Na, 8) the true state the next step starts from
    frozen: np.ndarray  # (Na, 8) where every agent out of the swarm is held
    x_meas: np.ndarray  # (Na, 8) the state the next step is sent
    u_prev: np.ndarray  # (Na, 3) the input applied last
    d_hat: np.ndarray  # (Na, 3) the disturbance estimate the next step is sent
    recorder: StepRecorder
    log_predictions: bool

    @property
    def hover(self) -> np.ndarray:
        """The input of an agent out of the swarm: the crate's hover, the input reference
        (hover (g, 0, 0) unless given) clamped to the input box."""
        inp = self.spec.inputs
        return np.clip(np.asarray(self.spec.u_ref, float), inp.min, inp.max)


def _manifest(solver: Solver | str, crate_dir: Path | None) -> Manifest:
    """The manifest of the crate in `crate_dir`, or of `solver` when there is no crate (e.g.
    the exact IPOPT baseline)."""
    if crate_dir is not None:
        return Manifest.load(crate_dir)
    if isinstance(solver, str) or solver.manifest is None:
        raise ValueError("simulate() without crate_dir needs a Solver with a manifest")
    return Manifest(dict(solver.manifest))


def _setup(
    spec: ProblemSpec,
    crate_dir: Path | None,
    solver: Solver | str,
    steps: int | None,
    seed: int | None,
    plant: Plant | None,
    log_predictions: bool,
) -> _Flight:
    """Check the controller against the spec, seed the noise, place the plant at the start."""
    sc = spec.scenario
    assert sc is not None
    man = _manifest(solver, crate_dir)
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
    if sc.plant.delay >= ts:
        raise ValueError(f"scenario.plant.delay ({sc.plant.delay} s) must be < horizon.ts ({ts} s)")
    flown = make_plant(spec, rng) if plant is None else plant

    x = np.zeros((na, NX))
    x[:, :3] = np.asarray(sc.start, float)
    flown.reset(x)
    # Agents out of the swarm from t = 0 draw no noise, not even the first measurement's.
    _tell_plant(flown, ~Roster(sc.events, na, ts).out_at_start())
    x_meas = flown.measured(rng)
    hover = np.tile(np.array([spec.model.g, 0.0, 0.0]), (na, 1))
    world = ObstacleWorld(sc.obstacles, seed, ts)
    obstacles = world.rows[:, :5]
    # The disturbance observer (estimator.enabled): updated from each new measurement, its
    # estimate goes into p's disturbance block; without it d = 0 (docs/model.md).
    estimator = DisturbanceEstimator(spec) if spec.estimator.enabled else None
    fl = _Flight(
        spec=spec,
        scenario=sc,
        layout=lay,
        manifest=man,
        crate_dir=crate_dir,
        steps=k_max,
        seed=seed,
        rng=rng,
        plant=flown,
        estimator=estimator,
        obstacles=obstacles,
        world=world,
        roster=Roster(sc.events, na, ts),
        x_true=x.copy(),
        frozen=x.copy(),
        x_meas=x_meas,
        u_prev=hover.copy(),
        d_hat=np.zeros((na, ND)),
        recorder=None,  # type: ignore[arg-type]  # set below, from the state after step 0's events
        log_predictions=log_predictions,
    )
    _events(fl, 0)
    fl.recorder = StepRecorder(
        ts,
        fl.x_true,
        fl.x_meas,
        hover,
        obstacles,
        spec.horizon.N,
        predictions=log_predictions,
        disturbance=estimator is not None,
        obstacles_true=world.rows,
        active=fl.roster.active,
    )
    return fl


def _tell_plant(plant: Plant, active: np.ndarray) -> None:
    """Tell the plant who is in the swarm (a plant without ``set_active`` draws noise for
    every agent)."""
    set_active = getattr(plant, "set_active", None)
    if set_active is not None:
        set_active(active)


def _events(fl: _Flight, k: int) -> None:
    """Apply the events falling on step k to the state step k starts from: a leaving agent
    is held where it is (``frozen``); a joining one is placed at rest at its position (or
    where it left) unless that is inside another active agent's separation cylinder or an
    obstacle (:class:`codegen.sim.world.Roster`; refused, it stays out); its disturbance
    estimate restarts, its previous input is hover. Agents out of the swarm are sent their
    held state, exactly."""
    for ev in fl.roster.due(k):
        i = ev.agent
        if ev.action == "leave":
            if not fl.roster.leave(k, ev).refused:
                fl.frozen[i] = fl.x_true[i]
        else:
            pos = fl.frozen[i, :3] if ev.position is None else np.asarray(ev.position, float)
            rows = fl.world.rows
            if not fl.roster.join(k, ev, pos, fl.x_true[:, :3], rows, fl.spec.separation).refused:
                xi = np.zeros(NX)
                xi[:3] = pos
                fl.plant.place(i, xi)
                fl.x_true[i] = xi
                fl.x_meas[i] = xi
                fl.u_prev[i] = fl.hover
        fl.d_hat[i] = 0.0
        if fl.estimator is not None:
            fl.estimator.reset_agent(i)
    out = ~fl.roster.active
    fl.x_meas[out] = fl.frozen[out]


def _references(fl: _Flight, k: int) -> tuple[np.ndarray, np.ndarray | None]:
    """x_ref (Na, 8) and, in a trajectory build, the (N+1, Na, 8) window sent at step k.

    With ``scenario.trajectories`` the window holds every agent's trajectory at t + j Ts; a
    set-point build is sent its row 0 (the point at t), a trajectory build row N as x_ref
    (not read). Without trajectories x_ref is the set-point in force, and a trajectory build's
    window repeats it. Agents out of the swarm get their held position at rest."""
    sc, ts, n = fl.scenario, fl.spec.horizon.ts, fl.spec.horizon.N
    na = fl.spec.agents
    out = ~fl.roster.active
    window: np.ndarray | None = None
    if sc.trajectories:
        window = reference_window(sc.trajectories, k * ts, n, ts)
        x_ref = window[n].copy() if fl.layout.trajectory else window[0].copy()
    else:
        x_ref = np.zeros((na, NX))
        x_ref[:, :3] = np.asarray(sc.reference_at(k * ts), float)
        if fl.layout.trajectory:
            window = np.repeat(x_ref[None], n + 1, axis=0)
    if out.any():
        rest = np.zeros((int(out.sum()), NX))
        rest[:, :3] = fl.frozen[out, :3]
        x_ref[out] = rest
        if window is not None:
            window[:, out] = rest
    if not fl.layout.trajectory:
        window = None
    return x_ref, window


def _step(fl: _Flight, ctl: Any, k: int) -> float:
    """Fly step k: solve at the measured state, apply the first input for Ts, move the
    obstacles, apply the next step's events, measure, update the estimate, record. Returns
    the solve time the solver reported (ms)."""
    spec, sc, na, ts = fl.spec, fl.scenario, fl.spec.agents, fl.spec.horizon.ts
    x_ref, window = _references(fl, k)
    d_sent = fl.d_hat.copy()
    obs_true = fl.world.rows
    obs_sent = sent_rows(obs_true, sc.obstacle_prediction)
    active = fl.roster.active.copy()
    inactive = (~active).astype(float)
    p = fl.layout.pack_p(
        fl.x_meas,
        fl.u_prev,
        x_ref,
        obs_sent,
        d_sent,
        inactive=inactive,
        reference_trajectory=window,
    )
    t0 = time.perf_counter()
    try:
        step = ctl.solve_raw(p, step=k)
    except FallbackExhaustedError as e:
        raise FallbackExhaustedError(
            f"flight stopped at t = {k * ts:.2f} s: {e}", e.step, e.last_good_step, e.cause
        ) from e
    rt_ms = (time.perf_counter() - t0) * 1e3
    u = np.asarray(step.u0, dtype=float).reshape(na, NU)
    if not active.all():
        u = u.copy()
        u[~active] = fl.hover  # what the crate answers for them; they are not flown
    delay = sc.plant.delay + (rt_ms * 1e-3 if sc.plant.delay_solve else 0.0)
    _tell_plant(fl.plant, active)
    x = fl.plant.step(u, ts, delay)
    for i in np.flatnonzero(~active):
        fl.plant.place(int(i), fl.frozen[i])
        x[i] = fl.frozen[i]
    fl.world.advance()
    x_before, fl.x_meas = fl.x_meas, fl.plant.measured(fl.rng)
    fl.x_true = np.array(x, float)
    if not active.all():
        fl.x_meas[~active] = fl.frozen[~active]
    if fl.estimator is not None:
        fl.d_hat = fl.estimator.update(x_before, u, fl.x_meas)
        for i in np.flatnonzero(~active):
            fl.estimator.reset_agent(int(i))
            fl.d_hat[i] = 0.0
    fl.u_prev = u
    _events(fl, k + 1)
    r = step.solution
    rec = fl.recorder.record(
        x=fl.x_true,
        x_measured=fl.x_meas,
        u=u,
        x_ref=x_ref,
        disturbance=d_sent,
        roundtrip_ms=rt_ms,
        delay_s=min(delay, ts),
        answer=r,
        recovered=step.recovered,
        prediction=_plan_positions(spec, fl.layout, p, r) if fl.log_predictions else None,
        obstacles_sent=obs_sent,
        obstacles_true=fl.world.rows,
        active=fl.roster.active,
        window=window,
    )
    return rec.solve_time_ms


def _finish(fl: _Flight, transport: str, wall_time_s: float) -> SimLog:
    """The flight's log: the recorded steps and what ran them."""
    man = fl.manifest
    return fl.recorder.finish(
        problem=fl.spec.to_dict(),
        scenario=fl.scenario.to_dict(),
        seed=fl.seed,
        transport=transport,
        versions=_versions(man.data.get("versions", {})),
        crate={
            "crate_dir": None if fl.crate_dir is None else str(fl.crate_dir),
            "problem_hash": man.data.get("problem_hash"),
            "solver": man.data.get("solver", {}),
        },
        wall_time_s=wall_time_s,
        plant=fl.plant.describe(),
        events=[o.to_dict() for o in fl.roster.outcomes],
    )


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

    ``solver``: a client ``Solver`` (any transport; it keeps its warm start; e.g. one of
    :func:`codegen.sim.controllers.open_controller`), or a transport kind of
    ``codegen.runtime.TRANSPORTS`` to open (and close) one on the crate.
    ``crate_dir`` None: a controller without a crate (its Solver carries the manifest).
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
    cdir = None if crate_dir is None else Path(crate_dir)
    fl = _setup(
        spec,
        cdir,
        solver,
        steps,
        seed,
        None if isinstance(plant, str) else plant,
        log_predictions,
    )
    t_wall = time.perf_counter()
    with _solver_scope(spec, solver, cdir, threads) as sv:
        ctl = _controller(sv, fl.layout, fl.u_prev)
        for k in range(fl.steps):
            solve_ms = _step(fl, ctl, k)
            if progress is not None:
                progress(k + 1, fl.steps, (k + 1) * spec.horizon.ts, solve_ms)
        name = getattr(sv.transport, "name", type(sv.transport).__name__)
    return _finish(fl, str(name), time.perf_counter() - t_wall)


def _plan_positions(spec: ProblemSpec, lay: Layout, p: np.ndarray, r: Any) -> np.ndarray:
    """Predicted positions (N, Na, 3) of the plan in answer `r`; NaN without a usable plan."""
    z = None if r is None else np.asarray(r.solution, float).reshape(-1)
    if z is None or z.size != lay.n_z or not np.all(np.isfinite(z)):
        return np.full((spec.horizon.N, spec.agents, 3), np.nan)
    return predicted_states(spec, p, z)[1:, :, :3]


__all__ = ["NO_ANSWER", "SimLog", "effective_spec", "simulate"]
