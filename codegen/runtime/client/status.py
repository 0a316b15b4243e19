"""The solver's exit statuses: the one table of their wire names and which of them are usable."""

from __future__ import annotations

#: The solver's exit statuses by their wire names (the crate's ExitStatus, src/solver/status.rs;
#: a test checks this table against the crate's ``cnmpc_exit_status_name``), in code order.
CONVERGED = "Converged"
NOT_CONVERGED_ITERATIONS = "NotConvergedIterations"
NOT_CONVERGED_OUT_OF_TIME = "NotConvergedOutOfTime"
NOT_CONVERGED_NOT_FINITE_COMPUTATION = "NotConvergedNotFiniteComputation"
CONVERGED_UNREACHABLE = "ConvergedUnreachable"
INFEASIBLE = "Infeasible"
EXIT_STATUSES = (
    CONVERGED,
    NOT_CONVERGED_ITERATIONS,
    NOT_CONVERGED_OUT_OF_TIME,
    NOT_CONVERGED_NOT_FINITE_COMPUTATION,
    CONVERGED_UNREACHABLE,
    INFEASIBLE,
)
#: The statuses whose plan is applied and replaces the warm start (a client's Solution.usable;
#: campaigns count the other steps as not converged): converged, converged on every term the
#: inputs can still influence, or Infeasible (no plan meets the planning constraints from this
#: state; the plan is the least-violating one found).
USABLE_STATUSES = frozenset({CONVERGED, CONVERGED_UNREACHABLE, INFEASIBLE})
#: A step on which the solver gave no answer (Python only: flown on the fallback plan).
NO_ANSWER = "NoAnswer"


def is_usable(status: str) -> bool:
    """True when a step with this exit status applies its plan (:data:`USABLE_STATUSES`)."""
    return status in USABLE_STATUSES
