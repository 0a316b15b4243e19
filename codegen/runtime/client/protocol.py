"""The protocol's data (docs/protocol.md): error codes, the members of a Run, and the answer to a
Run as one record that every transport builds and the :class:`~.solver.Solver` parses."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from .errors import SolverConnectionError

#: The members a Run request may carry (docs/protocol.md).
RUN_MEMBERS = frozenset(
    {
        "parameter",
        "initial_guess",
        "initial_lagrange_multipliers",
        "initial_penalty",
        "cold_start",
        "omit_multipliers",
    }
)

#: Most bytes one number takes on the wire: 24 characters ("-1.2345678901234567e-308", the
#: longest shortest-round-trip text of an f64) and a separator ", " (json.dumps' default).
NUMBER_BYTES = 26
#: Room for everything around the vectors: member names, the scalars, a token, whitespace.
ENVELOPE_BYTES = 4096
#: The floor of a derived request limit (the server's fixed default before it was derived).
MIN_REQUEST_BYTES = 1 << 20
#: The ceiling the server accepts for its request limit (MAX_REQUEST_BYTES_LIMIT, server.rs).
MAX_REQUEST_BYTES_LIMIT = 1 << 30


def run_request_bytes(n_p: int, n_z: int, n_f: int) -> int:
    """The largest Run a build of these sizes takes: p, an initial guess and initial
    multipliers, every number at full precision (docs/performance.md, "Past the paper")."""
    return NUMBER_BYTES * (n_p + n_z + n_f) + ENVELOPE_BYTES


def run_answer_bytes(n_z: int, n_f: int) -> int:
    """The largest answer to a Run: the solution and the multipliers at full precision."""
    return NUMBER_BYTES * (n_z + n_f) + ENVELOPE_BYTES


def default_max_request_bytes(n_p: int, n_z: int, n_f: int) -> int:
    """``server.max_request_bytes: null``: room for :func:`run_request_bytes`, rounded up to
    a KiB, at least :data:`MIN_REQUEST_BYTES`, at most :data:`MAX_REQUEST_BYTES_LIMIT`."""
    need = -(-run_request_bytes(n_p, n_z, n_f) // 1024) * 1024
    return min(max(need, MIN_REQUEST_BYTES), MAX_REQUEST_BYTES_LIMIT)


#: Error codes of the protocol, as in the crate's one table (ErrorCode, src/solver/status.rs,
#: and the CNMPC_ERR_* of its C header; a test checks that they agree). Transports written in
#: Python (in-process checks, solve-stdin, the IPOPT baseline) answer with these.
ERR_INVALID_ARGUMENT = 1000
ERR_INITIAL_GUESS = 1600
ERR_MULTIPLIERS = 1700
ERR_SOLVER = 2000
ERR_PARAMETER = 3003


def error_answer(code: int, message: str) -> dict:
    """An Error answer of the protocol (what a transport returns for a refused request)."""
    return {"type": "Error", "code": int(code), "message": message}


#: The members every answer to a Run must have (the others are optional: see RunAnswer).
REQUIRED_FIELDS = (
    "exit_status",
    "num_outer_iterations",
    "num_inner_iterations",
    "last_problem_norm_fpr",
    "delta_y_norm_over_c",
    "solve_time_ms",
    "penalty",
    "solution",
    "lagrange_multipliers",
)


@dataclass(frozen=True, kw_only=True)
class RunAnswer:
    """The answer to a Run, its members in the crate server's order (src/net/protocol.rs).

    The members of :data:`REQUIRED_FIELDS` are always there; the others are None when a solver
    does not give them: a plain OpEn server gives none of the crate's extensions,
    solve-stdin and the IPOPT baseline no evaluation counts. `solution` is z,
    `lagrange_multipliers` y (sequences or arrays).
    """

    exit_status: str
    num_outer_iterations: int
    num_inner_iterations: int
    last_problem_norm_fpr: float
    delta_y_norm_over_c: float
    f2_norm: float | None = None
    f_inf_norm: float | None = None
    solve_time_ms: float
    penalty: float
    num_unreachable: int | None = None
    #: The violation left: terms deeper than the infeasibility tolerance, and the worst depth
    #: (metres inside a cylinder, radians of rate excess; 0 when every term is met).
    num_violated: int | None = None
    max_depth: float | None = None
    #: The solve's work: cost-and-gradient and cost-only evaluations (machine-independent).
    num_gradient_evaluations: int | None = None
    num_cost_evaluations: int | None = None
    solution: Any = field(repr=False)
    lagrange_multipliers: Any = field(repr=False)
    cost: float | None = None
    violations: dict[str, float] | None = None
    initial_guess_source: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The answer as the protocol's JSON object: the members of :data:`REQUIRED_FIELDS`, and
        each other one that has a value."""
        out: dict[str, Any] = {}
        for f in fields(RunAnswer):
            value = getattr(self, f.name)
            if value is not None or f.name in REQUIRED_FIELDS:
                out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, answer: Mapping[str, Any]) -> RunAnswer:
        """The record of a decoded answer; SolverConnectionError when a member of
        :data:`REQUIRED_FIELDS` is missing. Members this client does not know are ignored."""
        missing = [k for k in REQUIRED_FIELDS if k not in answer]
        if missing:
            raise SolverConnectionError(f"invalid answer to Run: missing {missing}")
        values: dict[str, Any] = {f.name: answer.get(f.name) for f in fields(RunAnswer)}
        return cls(**values)
