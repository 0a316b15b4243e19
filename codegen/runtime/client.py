"""The Python client of the generated server, importable as `codegen.runtime.client`.

The code lives in one file, templates/client/cnmpc_client.py (package data
`cnmpc_gen_templates`), which is also copied verbatim into every crate as
`python/cnmpc_client.py`. This shim loads that file and re-exports its public names.
"""

from __future__ import annotations

import importlib.util
import sys
from importlib import resources
from pathlib import Path

#: Where the client's source is (the file copied into crates).
CLIENT_SOURCE = Path(str(resources.files("cnmpc_gen_templates"))) / "client" / "cnmpc_client.py"
_NAME = "codegen._cnmpc_client"


def _load():
    if _NAME in sys.modules:
        return sys.modules[_NAME]
    spec = importlib.util.spec_from_file_location(_NAME, CLIENT_SOURCE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[_NAME] = module  # dataclasses look their module up while the file executes
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_NAME]
        raise
    return module


impl = _load()

CONVERGED = impl.CONVERGED
CONVERGED_UNREACHABLE = impl.CONVERGED_UNREACHABLE
EXIT_STATUSES = impl.EXIT_STATUSES
NOT_CONVERGED_ITERATIONS = impl.NOT_CONVERGED_ITERATIONS
NOT_CONVERGED_NOT_FINITE = impl.NOT_CONVERGED_NOT_FINITE
NOT_CONVERGED_OUT_OF_TIME = impl.NOT_CONVERGED_OUT_OF_TIME
NO_ANSWER = impl.NO_ANSWER
USABLE_STATUSES = impl.USABLE_STATUSES
is_usable = impl.is_usable
ControlStep = impl.ControlStep
ERR_INITIAL_GUESS = impl.ERR_INITIAL_GUESS
ERR_INVALID_ARGUMENT = impl.ERR_INVALID_ARGUMENT
ERR_MULTIPLIERS = impl.ERR_MULTIPLIERS
ERR_PARAMETER = impl.ERR_PARAMETER
ERR_SOLVER = impl.ERR_SOLVER
RUN_MEMBERS = impl.RUN_MEMBERS
error_answer = impl.error_answer
FallbackExhaustedError = impl.FallbackExhaustedError
FallbackPlan = impl.FallbackPlan
ResilientController = impl.ResilientController
DEFAULT_MAX_RESPONSE_BYTES = impl.DEFAULT_MAX_RESPONSE_BYTES
DEFAULT_TIMEOUT = impl.DEFAULT_TIMEOUT
TOKEN_ENV = impl.TOKEN_ENV
Dimensions = impl.Dimensions
OneShotTcpTransport = impl.OneShotTcpTransport
ServerProcess = impl.ServerProcess
ServerStartError = impl.ServerStartError
Solution = impl.Solution
Solver = impl.Solver
SolverConnectionError = impl.SolverConnectionError
SolverError = impl.SolverError
SolverTimeoutError = impl.SolverTimeoutError
TcpTransport = impl.TcpTransport
Transport = impl.Transport
read_manifest = impl.read_manifest
server_binary = impl.server_binary
server_command = impl.server_command

__all__ = list(impl.__all__) + ["CLIENT_SOURCE", "impl"]
assert set(impl.__all__) <= set(globals()), "codegen.runtime.client is missing a public name"
