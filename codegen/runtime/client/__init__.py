"""Python client of a cnmpc-gen solver server (docs/client.md, protocol: docs/protocol.md).

Standard library only; numpy is optional (inputs may be sequences or numpy arrays; results are
numpy arrays when numpy can be imported, else lists). This package is the whole client: it is
importable as ``codegen.runtime.client`` from cnmpc-gen and copied into every generated crate as
``python/cnmpc_client/`` (vendor that folder next to your controller), so its modules import
each other relatively and nothing but the standard library.

    with Solver.start("generated/formation_4") as s:      # runs the crate's server binary
        sol = s.solve(x0=x0, u_prev=u_prev, x_ref=x_ref, obstacles=[(3, 0, 1, 0.8, 10)])
        apply(sol.u0)                                      # (Na, 3): T, phi_ref, theta_ref

A :class:`Solver` talks through a :class:`Transport` (request dict in, answer dict out).
:meth:`Solver.start` / :meth:`Solver.connect` use :class:`TcpTransport` (one persistent TCP
connection, TCP_NODELAY, one JSON line per answer) or, with ``compat=True``,
:class:`OneShotTcpTransport` (OpEn's framing: connect, send, half-close, read to EOF). Every TCP
call is bounded in time (``timeout``) and in response size (``max_response_bytes``).

Modules: ``status`` (exit statuses), ``errors``, ``protocol`` (error codes, Run members, the
answer record), ``manifest`` (manifest, server command, sizes), ``arrays`` (checks and packing
of numbers), ``process`` (the server as a child process), ``transport``, ``solver``,
``resilient`` (flying on the last plan while the server is recovered).
"""

from __future__ import annotations

from .errors import (
    FallbackExhaustedError,
    ServerStartError,
    SolverConnectionError,
    SolverError,
    SolverTimeoutError,
)
from .manifest import TOKEN_ENV, Dimensions, read_manifest, server_binary, server_command
from .process import ServerProcess
from .protocol import (
    ERR_INITIAL_GUESS,
    ERR_INVALID_ARGUMENT,
    ERR_MULTIPLIERS,
    ERR_PARAMETER,
    ERR_SOLVER,
    RUN_MEMBERS,
    RunAnswer,
    default_max_request_bytes,
    error_answer,
    run_answer_bytes,
    run_request_bytes,
)
from .resilient import ControlStep, FallbackPlan, ResilientController
from .solver import Solution, Solver, answer_limit
from .status import (
    CONVERGED,
    CONVERGED_UNREACHABLE,
    EXIT_STATUSES,
    INFEASIBLE,
    NO_ANSWER,
    NOT_CONVERGED_ITERATIONS,
    NOT_CONVERGED_NOT_FINITE_COMPUTATION,
    NOT_CONVERGED_OUT_OF_TIME,
    USABLE_STATUSES,
    is_usable,
)
from .transport import (
    DEFAULT_MAX_RESPONSE_BYTES,
    DEFAULT_TIMEOUT,
    OneShotTcpTransport,
    TcpTransport,
    Transport,
)

__all__ = [
    "CONVERGED",
    "CONVERGED_UNREACHABLE",
    "EXIT_STATUSES",
    "INFEASIBLE",
    "NOT_CONVERGED_ITERATIONS",
    "NOT_CONVERGED_NOT_FINITE_COMPUTATION",
    "NOT_CONVERGED_OUT_OF_TIME",
    "NO_ANSWER",
    "USABLE_STATUSES",
    "is_usable",
    "ERR_INITIAL_GUESS",
    "ERR_INVALID_ARGUMENT",
    "ERR_MULTIPLIERS",
    "ERR_PARAMETER",
    "ERR_SOLVER",
    "RUN_MEMBERS",
    "RunAnswer",
    "default_max_request_bytes",
    "error_answer",
    "run_answer_bytes",
    "run_request_bytes",
    "ControlStep",
    "DEFAULT_MAX_RESPONSE_BYTES",
    "DEFAULT_TIMEOUT",
    "Dimensions",
    "FallbackExhaustedError",
    "FallbackPlan",
    "OneShotTcpTransport",
    "ServerProcess",
    "ResilientController",
    "ServerStartError",
    "Solution",
    "Solver",
    "SolverConnectionError",
    "SolverError",
    "SolverTimeoutError",
    "TOKEN_ENV",
    "TcpTransport",
    "Transport",
    "answer_limit",
    "read_manifest",
    "server_binary",
    "server_command",
]
