"""Surviving a lost solver: the last good plan (:class:`FallbackPlan`) and a controller that
flies it while the server is recovered (:class:`ResilientController`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .arrays import checked, np, reshape, vector
from .errors import (
    FallbackExhaustedError,
    ServerStartError,
    SolverConnectionError,
    SolverError,
)
from .solver import Solution, Solver


class FallbackPlan:
    """The last good plan z and the inputs to fly when no new solution comes.

    :meth:`accept` stores the z solved at step k (its input 0 is applied at k). At a later step
    k + j without a usable solution, :meth:`fallback` returns input j of that plan (the plan
    shifted by j steps), for j = 1 .. N-1; at j = N the plan has run out and it raises
    :class:`FallbackExhaustedError` naming the step: N steps in a row without a solution, the
    flight cannot continue safely. Steps are the controller's own step numbers (any ints that
    grow by one per control period). `inputs`: values per agent and step (the crate's
    ``Dimensions.nu``). `hover`: the input of an inactive agent (``Dimensions.hover``, the
    crate's answer for it); with it, :meth:`fallback` holds hover for the agents its
    `inactive` flags mark (an agent that left after the plan was solved), whatever the plan
    says for them.
    Holds plain floats: no numpy needed.
    """

    def __init__(
        self, horizon: int, agents: int, inputs: int, hover: Sequence[float] | None = None
    ):
        if int(horizon) < 1 or int(agents) < 1 or int(inputs) < 1:
            raise ValueError(
                f"horizon, agents and inputs must be >= 1, provided {horizon}, {agents}, {inputs}"
            )
        self.horizon, self.agents, self.inputs = int(horizon), int(agents), int(inputs)
        self.hover = None if hover is None else [float(v) for v in hover]
        if self.hover is not None and len(self.hover) != self.inputs:
            raise ValueError(f"hover: expected {self.inputs} values, provided {len(self.hover)}")
        self.z: list[float] | None = None
        self.last_good_step: int | None = None
        self.fallback_steps = 0  # steps flown on the fallback, in all

    @property
    def width(self) -> int:
        """Numbers per input of the plan: inputs * Na."""
        return self.inputs * self.agents

    def accept(self, z: Any, step: int) -> None:
        """Store the z (inputs N Na values, any finite sequence or array) solved at `step`."""
        shp, flat = checked("z", z)
        if len(flat) != self.horizon * self.width:
            raise ValueError(
                f"z: expected {self.horizon * self.width} values ({self.inputs} N Na), "
                f"provided shape {shp}"
            )
        self.z, self.last_good_step = flat, int(step)

    def age(self, step: int) -> int | None:
        """Steps since the last good plan (None: no plan)."""
        return None if self.last_good_step is None else int(step) - self.last_good_step

    def remaining(self, step: int) -> int:
        """How many steps from `step` on (included) the plan can still cover."""
        age = self.age(step)
        return 0 if age is None else max(0, min(self.horizon - age, self.horizon - 1))

    def fallback(
        self, step: int, cause: BaseException | None = None, inactive: Sequence[float] = ()
    ) -> Any:
        """Input (Na, 3) of the shifted plan for `step`, with `hover` for the agents whose
        flag in `inactive` (Na values, 1: inactive; empty: none) is set; counts the step as
        flown on the fallback. FallbackExhaustedError (chained from `cause`) when the plan
        has none."""
        age, z = self.age(step), self.z
        if age is None or z is None or not 1 <= age < self.horizon:
            why = (
                "no solution yet, so no plan to fall back on"
                if age is None
                else f"the last solution was at step {self.last_good_step}, {age} steps ago: its "
                f"plan covers {self.horizon - 1} steps (horizon N = {self.horizon})"
            )
            if age is not None and age < 1:
                why = f"step {step} is not after the last solution (step {self.last_good_step})"
            msg = f"step {step}: no usable solution and no fallback input left: {why}"
            if cause is not None:
                msg += f"; last failure: {cause}"
            raise FallbackExhaustedError(msg, int(step), self.last_good_step, cause) from cause
        self.fallback_steps += 1
        u = z[age * self.width : (age + 1) * self.width]
        if self.hover is not None and any(inactive):
            u = list(u)
            for i, flag in enumerate(inactive):
                if flag:
                    u[i * self.inputs : (i + 1) * self.inputs] = self.hover
        return self._rows(u)

    def guess(self, step: int) -> Any:
        """z for `step`: the plan shifted to start at `step`, its last input repeated to fill
        the horizon (the initial guess for a server that lost its warm start); None without
        a plan or when it has run out."""
        age, z = self.age(step), self.z
        if age is None or z is None or not 0 <= age < self.horizon:
            return None
        w = self.width
        last = z[-w:]
        return vector(z[age * w :] + last * age)

    def _rows(self, flat: list[float]) -> Any:
        if np is not None:
            return np.array(flat, dtype=float).reshape(self.agents, self.inputs)
        return reshape(list(flat), (self.agents, self.inputs))


@dataclass(frozen=True)
class ControlStep:
    """What :class:`ResilientController` decided for one step: apply `u0` (Na, 3).
    `recovered`: flown on the fallback plan (`solution` None when the solver gave no answer,
    else its non-finite answer); `error` says why; `recovery` what was done to the solver
    (``"restarted"``, ``"reconnected"``, ``"failed: ..."``) or None."""

    step: int
    u0: Any
    solution: Solution | None
    recovered: bool
    error: str | None = None
    recovery: str | None = None


class ResilientController:
    """A :class:`Solver` that survives losing its server: one step per control period.

    Each :meth:`solve_raw` / :meth:`solve` returns a :class:`ControlStep`. A finite answer is
    applied and becomes the :class:`FallbackPlan`, whatever its status: an ``Infeasible`` one
    too (no plan meets the planning constraints from this state; it is the least-violating plan
    found, like a converged one it replaces the warm start). When the solver gives no answer
    (SolverConnectionError: the server died, hung past the timeout or the network broke) or a
    non-finite one, the step flies the shifted plan's input, and a lost solver is recovered at
    once (:meth:`Solver.recover`: restart a server the Solver started, else reconnect; tried
    again at every later step while it fails). The first solve after a recovery sends the
    shifted plan as ``initial_guess`` (a restarted server starts cold). N steps in a row
    without a solution raise :class:`FallbackExhaustedError`. SolverError (a refused request)
    and ValueError (bad arguments) propagate: they are not faults of the server.

        ctl = ResilientController(Solver.start(crate))
        for k in itertools.count():
            apply(ctl.solve(x0, u_prev, x_ref, obstacles, step=k).u0)
    """

    def __init__(
        self,
        solver: Solver,
        *,
        plan: FallbackPlan | None = None,
        recover: bool = True,
        recover_timeout: float = 5.0,
        multipliers: bool = True,
    ):
        d = solver._dims()
        self.multipliers = multipliers  # False: answers without them (Solver.solve_raw)
        self.solver = solver
        self.plan = plan if plan is not None else FallbackPlan(d.horizon, d.agents, d.nu, d.hover)
        self.recover, self.recover_timeout = recover, float(recover_timeout)
        self.recoveries = 0  # successful recoveries
        self._next_step = 0
        self._lost: BaseException | None = None  # the failure while the solver is lost
        self._send_guess = False

    @property
    def lost(self) -> bool:
        """True while the solver is unreachable (recovery failed or disabled)."""
        return self._lost is not None

    def solve(self, *terms: Any, step: int | None = None, **named: Any) -> ControlStep:
        """One step in the problem's terms: x0, u_prev, x_ref, obstacles, disturbance and the
        keywords obstacle_velocity, inactive, reference_trajectory, as
        :meth:`Solver.pack_parameter` takes them."""
        return self.solve_raw(self.solver.pack_parameter(*terms, **named), step)

    def solve_raw(self, p: Any, step: int | None = None) -> ControlStep:
        """One step with the flat parameter p; `step` None: one more than the last call's."""
        k = self._next_step if step is None else int(step)
        self._next_step = k + 1
        recovery = None
        if self._lost is not None and self.recover:  # without recover: just try again
            recovery = self._recover(k)
            if self._lost is not None:
                return self._fallback(k, self._lost, None, recovery, p)
        guess = self.plan.guess(k) if self._send_guess else None
        try:
            sol = self.solver.solve_raw(p, initial_guess=guess, multipliers=self.multipliers)
        except SolverConnectionError as e:
            self._lost = e
            out = self._fallback(k, e, None, None, p)  # raises first when the plan has run out
            return ControlStep(k, out.u0, None, True, out.error, self._recover(k))
        self._send_guess = False
        z = sol.solution
        if len(z) == self.plan.horizon * self.plan.width and all(map(math.isfinite, z)):
            self.plan.accept(z, k)
            return ControlStep(k, sol.u0, sol, False, None, recovery)
        return self._fallback(k, None, sol, recovery, p)

    def _inactive(self, p: Any) -> list[float]:
        """The inactive flags of the request's p (empty: the build has no such block)."""
        d = self.solver.dims
        if d is None or "inactive" not in d.p_offsets:
            return []
        off = d.p_offsets["inactive"]
        return checked("p", p, (d.n_p,))[1][off : off + d.agents]

    def _fallback(
        self,
        k: int,
        error: BaseException | None,
        sol: Solution | None,
        recovery: str | None,
        p: Any,
    ) -> ControlStep:
        if error is not None:
            why = f"no answer: {error}"
        else:
            assert sol is not None  # without an error the step has the solver's answer
            why = f"non-finite solution ({sol.exit_status})"
        cause = error if error is not None else RuntimeError(why)
        u0 = self.plan.fallback(k, cause, self._inactive(p))
        return ControlStep(k, u0, sol, True, why, recovery)

    def _recover(self, k: int) -> str | None:
        if not self.recover:
            return None
        try:
            how = self.solver.recover(self.recover_timeout)
        except (SolverConnectionError, SolverError, ServerStartError, OSError) as e:
            self._lost = e
            return f"failed: {e}"
        self._lost = None
        self._send_guess = True
        self.recoveries += 1
        return how
