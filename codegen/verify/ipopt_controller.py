"""The exact baseline as a closed-loop controller: IPOPT behind the client's transport seam.

:class:`IpoptTransport` answers the request dicts of docs/protocol.md (Ping / Run / Kill) with
:class:`codegen.verify.ipopt.IpoptReference` (finite cylinders, separation half-height, L1
slacks), so ``Solver(IpoptTransport(spec), manifest=t.manifest())`` flies the exact optimum
through the same client, simulator and logs as the crate. It keeps the crate server's warm
start: without ``initial_guess`` the previous solution shifted by one step (last step
repeated), the hover guess on the first call and after ``cold_start``; an agent whose inactive
flag (p's ``inactive`` block) changed since the last Run starts from hover on every stage
(its warm start dropped, as the crate does when an agent leaves or joins).

Answer fields are the server's, computed as follows: ``exit_status`` from IPOPT's return status
(Solve_Succeeded and Solved_To_Acceptable_Level -> Converged, or Infeasible when the plan lies
deeper than ``solver.infeasibility_tolerance`` inside this controller's planning sets, measured
as the audit measures it (:func:`codegen.verify.metrics.plan_depths`: no plan meets the sets
from this state, the one returned is IPOPT's least-violating), Maximum_Iterations_Exceeded ->
NotConvergedIterations, time limits -> NotConvergedOutOfTime, any other status ->
NotConvergedIterations with IPOPT's finite last iterate, NotConvergedNotFiniteComputation with
the initial guess when that iterate is not finite); ``num_outer_iterations`` 1;
``num_inner_iterations`` IPOPT's iterations; ``last_problem_norm_fpr`` IPOPT's final dual
infeasibility; ``delta_y_norm_over_c`` 0; ``penalty`` the slack weight; ``num_unreachable`` the
slacks above 1e-6 (terms the solve could not satisfy); ``num_violated`` and ``max_depth`` the
terms of that measure deeper than the tolerance and the deepest one. ``cost``, ``f2_norm``,
``f_inf_norm`` and ``violations`` are recomputed in NumPy from the returned inputs (Euler
rollout): F holds docs/model.md's h terms (unscaled, with this controller's margins) in the
layout's order. ``lagrange_multipliers`` is ``[]``. ``initial_lagrange_multipliers`` and
``initial_penalty`` are accepted (length-checked) and ignored; the request ``timeout`` does not
apply (use ``max_time_ms``).
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

from codegen.runtime.client import (
    CONVERGED,
    ERR_INITIAL_GUESS,
    ERR_INVALID_ARGUMENT,
    ERR_MULTIPLIERS,
    ERR_PARAMETER,
    INFEASIBLE,
    NOT_CONVERGED_ITERATIONS,
    NOT_CONVERGED_NOT_FINITE_COMPUTATION,
    NOT_CONVERGED_OUT_OF_TIME,
    RUN_MEMBERS,
    RunAnswer,
    SolverConnectionError,
    error_answer,
)
from codegen.spec.layout import NU, Layout
from codegen.spec.models import ProblemSpec
from codegen.verify import metrics
from codegen.verify.ipopt import SLACK_WEIGHT, IpoptReference, ReferenceResult

__all__ = ["IpoptTransport", "exit_status", "hover_agents", "inactive_flags"]

_OUT_OF_TIME = ("Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded")


def exit_status(ipopt_status: str, finite: bool, infeasible: bool = False) -> str:
    """The server's exit status for an IPOPT return status (see the module docstring);
    `infeasible`: the plan violates the planning sets by more than the tolerance."""
    if not finite:
        return NOT_CONVERGED_NOT_FINITE_COMPUTATION
    if ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        return INFEASIBLE if infeasible else CONVERGED
    if ipopt_status in _OUT_OF_TIME:
        return NOT_CONVERGED_OUT_OF_TIME
    return NOT_CONVERGED_ITERATIONS


def inactive_flags(layout: Layout, p: np.ndarray) -> np.ndarray:
    """(Na,) bool: the agents p marks inactive (its ``inactive`` block, flag 1)."""
    return np.asarray(layout.unpack_p(p)["inactive"], float) > 0.5


def hover_agents(
    z: np.ndarray, layout: Layout, agents: np.ndarray, hover: np.ndarray
) -> np.ndarray:
    """z with every stage's inputs of the ``agents`` (a (Na,) bool mask) set to ``hover``
    (3,): the warm start of an agent that left or joined is dropped (docs/model.md)."""
    if not np.any(agents):
        return z
    u = layout.z_to_inputs(z).copy()
    u[:, agents, :] = hover
    return layout.inputs_to_z(u)


def _vector(name: str, value: Any, length: int, code: int) -> np.ndarray | dict:
    """value as a finite float vector of `length`, or an error answer."""
    if not isinstance(value, (list, tuple, np.ndarray)):
        return error_answer(ERR_INVALID_ARGUMENT, f'"{name}" must be an array of numbers')
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return error_answer(ERR_INVALID_ARGUMENT, f'"{name}" must be an array of numbers')
    if arr.ndim != 1:
        return error_answer(ERR_INVALID_ARGUMENT, f'"{name}" must be a flat array of numbers')
    if not np.all(np.isfinite(arr)):
        return error_answer(ERR_INVALID_ARGUMENT, f'"{name}" holds a non-finite number')
    if arr.size != length:
        return error_answer(
            code, f'wrong length of "{name}": provided {arr.size}, expected {length}'
        )
    return arr


class IpoptTransport:
    """IPOPT on the exact OCP of `spec` behind the Transport protocol (see module docstring).

    Margins are added to r_safety and to every active obstacle radius (0: the nominal sets);
    ``separation_margin=None`` plans with the problem's own separation margins, as the crate
    does (vertical and soft ones included). The NLP is built once here; each Run only solves.
    """

    name = "ipopt"

    def __init__(
        self,
        spec: ProblemSpec,
        *,
        separation_margin: float | None = 0.0,
        obstacle_margin: float = 0.0,
        slack_weight: float = SLACK_WEIGHT,
        tol: float = 1e-8,
        max_iter: int = 3000,
        max_time_ms: float | None = None,
        screen: bool = True,
    ):
        for label, v in (
            ("separation_margin", separation_margin),
            ("obstacle_margin", obstacle_margin),
        ):
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{label} must be a finite number >= 0, got {v!r}")
        self.spec = spec
        self.layout = Layout.from_spec(spec)
        self.reference = IpoptReference(
            spec,
            tol=tol,
            max_iter=max_iter,
            separation_margin=separation_margin,
            obstacle_margin=obstacle_margin,
            slack_weight=slack_weight,
            max_time_ms=max_time_ms,
            screen=screen,
        )
        u = np.clip(np.asarray(spec.u_ref, float), spec.inputs.min, spec.inputs.max)
        self._cold = np.tile(u, self.layout.n_z // NU)
        self._previous: np.ndarray | None = None
        self._flags: np.ndarray | None = None  #: the inactive flags of the last Run
        self.last: ReferenceResult | None = None  #: IPOPT's result of the last Run
        self._lock = threading.Lock()
        self._closed = False

    def __repr__(self) -> str:
        return f"<IpoptTransport {self.spec.name} Na={self.layout.agents}>"

    def manifest(self) -> dict:
        """The manifest keys the client reads (dimensions and layouts), from the Layout."""
        lay = self.layout
        return {
            "name": self.spec.name,
            "agents": lay.agents,
            "horizon": lay.horizon,
            "ts": self.spec.horizon.ts,
            "obstacle_capacity": lay.capacity,
            "n_z": lay.n_z,
            "n_p": lay.n_p,
            "n_f": lay.n_f,
            "layout": lay.as_dict(),
            "solver": {
                "name": "ipopt",
                "slack_weight": self.reference.slack_weight,
                "r_safety": self.reference.r_safety,
                "obstacle_margin": self.reference.obstacle_margin,
            },
            "spec": self.spec.to_dict(),
        }

    def request(
        self, request: dict, timeout: float | None = None, expect_answer: bool = True
    ) -> dict:
        with self._lock:
            if self._closed:
                raise SolverConnectionError(f"{self!r} is closed")
            kinds = sorted(set(request) - {"token"})
            if len(kinds) != 1 or kinds[0] not in ("Ping", "Kill", "Run"):
                return error_answer(
                    ERR_INVALID_ARGUMENT,
                    f"expected exactly one request kind of Ping, Kill, Run; got {kinds}",
                )
            if "Ping" in request:
                return {"Pong": request["Ping"]}
            if "Kill" in request:
                self._closed = True
                return {"Killed": request["Kill"]} if expect_answer else {}
            run = request["Run"]
            if not isinstance(run, dict):
                return error_answer(ERR_INVALID_ARGUMENT, '"Run" must be an object')
            return self._run(run)

    def close(self) -> None:
        """Nothing to stop (in-process); later requests fail. Idempotent."""
        with self._lock:
            self._closed = True

    # -- internals ----------------------------------------------------------------------------
    def _run(self, run: dict) -> dict:
        lay = self.layout
        unknown = sorted(set(run) - RUN_MEMBERS)
        if unknown:
            return error_answer(ERR_INVALID_ARGUMENT, f"unknown member {unknown[0]!r} of Run")
        if "parameter" not in run:
            return error_answer(ERR_INVALID_ARGUMENT, 'missing member "parameter" of Run')
        p = _vector("parameter", run["parameter"], lay.n_p, ERR_PARAMETER)
        if isinstance(p, dict):
            return p
        flags = inactive_flags(lay, p)
        guess, cold = run.get("initial_guess"), run.get("cold_start")
        if cold is not None and not isinstance(cold, bool):
            return error_answer(ERR_INVALID_ARGUMENT, '"cold_start" must be a boolean or null')
        if guess is not None and cold:
            return error_answer(
                ERR_INVALID_ARGUMENT, "cold_start together with an initial_guess is contradictory"
            )
        if guess is not None:
            guess = _vector("initial_guess", guess, lay.n_z, ERR_INITIAL_GUESS)
            if isinstance(guess, dict):
                return guess
            source = "client"
        elif cold or self._previous is None:
            guess, source = self._cold.copy(), "cold"
        else:
            k = lay.agents * NU
            guess = np.concatenate([self._previous[k:], self._previous[-k:]])
            source = "warm"
            if self._flags is not None:  # an agent that left or joined starts from hover
                guess = hover_agents(guess, lay, flags != self._flags, self._cold[:NU])
        if run.get("initial_lagrange_multipliers") is not None:
            y = _vector(
                "initial_lagrange_multipliers",
                run["initial_lagrange_multipliers"],
                lay.n_f,
                ERR_MULTIPLIERS,
            )
            if isinstance(y, dict):
                return y
        c = run.get("initial_penalty")
        if c is not None and (
            isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) or c <= 0
        ):
            return error_answer(
                ERR_INVALID_ARGUMENT, '"initial_penalty" must be a finite number > 0 or null'
            )
        res = self.last = self.reference.solve(p, guess)
        self._flags = flags
        finite = bool(np.all(np.isfinite(res.z)))
        z = (
            res.z
            if finite
            else np.clip(guess, self.reference._lbx[: lay.n_z], self.reference._ubx[: lay.n_z])
        )
        tol = self.spec.solver.infeasibility_tolerance
        depths = metrics.plan_depths(self.spec, self.reference, p, z)
        status = exit_status(res.status, finite, depths.max() > tol)
        if finite:
            self._previous = z.copy()
        f = self.constraint_map(p, z)
        fam = {b.name: f[b.offset : b.stop] for b in lay.f_blocks}
        return RunAnswer(
            exit_status=status,
            num_outer_iterations=1,
            num_inner_iterations=res.iterations,
            last_problem_norm_fpr=res.inf_du if math.isfinite(res.inf_du) else 0.0,
            delta_y_norm_over_c=0.0,
            f2_norm=float(np.linalg.norm(f)),
            f_inf_norm=float(np.max(f, initial=0.0)),
            solve_time_ms=res.solve_time_ms,
            penalty=self.reference.slack_weight,
            num_unreachable=res.num_active_slacks,
            num_violated=depths.num_violated(tol),
            max_depth=depths.max(),
            solution=z.tolist(),
            lagrange_multipliers=[],
            cost=metrics.cost(self.spec, p, z),
            violations={k: float(np.max(v, initial=0.0)) for k, v in fam.items()},
            initial_guess_source=source,
        ).to_dict()

    def constraint_map(self, p: np.ndarray, z: np.ndarray) -> np.ndarray:
        """F(z, p) >= 0 in plain NumPy: docs/model.md's h terms (this controller's radii), in the
        order of Layout.f_blocks (obstacle (j, i, s), separation (j, pair), rate (j, i, 4))."""
        ref, lay = self.reference, self.layout
        a = ref.term_values_np(p, z)
        h = np.prod(np.maximum(a, 0.0), axis=1)
        u = lay.z_to_inputs(z)
        prev = np.concatenate([lay.unpack_p(p)["u_prev"][None], u[:-1]])
        d = u[..., 1:3] - prev[..., 1:3]  # (N, Na, 2)
        lim = np.asarray(self.spec.inputs.rate_max, float)
        rate = np.stack(
            [-d[..., 0] - lim[0], d[..., 0] - lim[0], -d[..., 1] - lim[1], d[..., 1] - lim[1]],
            axis=-1,
        )
        return np.concatenate([h, np.maximum(rate, 0.0).ravel()])
