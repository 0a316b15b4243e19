"""Every error type the library raises on purpose, in one module (no stage imports another's).

The command line maps them to exit codes (cli.py): problem-file and input errors -> 2,
build failures -> 3. Errors of the solver itself (``SolverError`` with the crate's error code,
connection errors, fallback and server start failures) are defined by the stdlib-only client,
``codegen.runtime.client``, which is vendored into crates and cannot import this package; they
are re-exported here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Issue:
    """One thing wrong with a problem file."""

    location: str  # "file:line", or "--set key=value" for an override
    path: str  # dotted key path, e.g. "weights.Qx[3]"; "" for whole-file problems
    message: str

    def __str__(self) -> str:
        if self.path:
            return f"{self.location}: {self.path}: {self.message}"
        return f"{self.location}: {self.message}"


class ProblemFileError(ValueError):
    """All issues found in a problem file; ``str()`` gives one line per issue."""

    def __init__(self, issues: Sequence[Issue]):
        self.issues = list(issues)
        super().__init__("\n".join(str(i) for i in self.issues))


class BuildError(RuntimeError):
    """A build step failed; `details` holds the tool's full output."""

    def __init__(self, message: str, details: str = ""):
        super().__init__(message)
        self.details = details


class CrossTargetError(BuildError):
    """A cross-build cannot work; `install` lists the commands that fix it."""

    def __init__(self, message: str, install: list[str] | None = None):
        super().__init__(message)
        self.install = install or []


class ScenarioError(ValueError):
    """A scenario cannot be generated; ``key`` is the path below ``scenario`` to blame."""

    def __init__(self, key: str, message: str):
        self.key, self.message = key, message
        super().__init__(f"scenario.{key}: {message}")


class TransportUnavailable(RuntimeError):
    """The requested way of reaching a solver cannot be used here (e.g. a missing library)."""


class InProcessError(TransportUnavailable):
    """The crate's shared library is missing, cannot be loaded or does not match its manifest."""


class PlantUnavailable(TransportUnavailable):
    """A plant cannot be flown here (its optional dependency, e.g. rotorpy, is missing);
    the message says what to install."""


class IdentificationError(ValueError):
    """A flight log cannot identify the model: names the column, row or parameter to blame."""


class ExportError(ValueError):
    """A flight cannot be exported (``cnmpc-gen export``): names the run folder, format or
    output to blame; nothing was written."""


class MissingExtra(ValueError):
    """An optional dependency is not installed; the message gives the install command
    (``pip install 'cnmpc-gen[EXTRA]'``)."""


# The client's own errors, imported last: importing the client runs codegen.runtime's
# __init__, which imports the classes above from this module.
from codegen.runtime.client.errors import (  # noqa: E402
    FallbackExhaustedError,
    ServerStartError,
    SolverConnectionError,
    SolverError,
    SolverTimeoutError,
)

__all__ = [
    "BuildError",
    "CrossTargetError",
    "ExportError",
    "FallbackExhaustedError",
    "IdentificationError",
    "InProcessError",
    "Issue",
    "MissingExtra",
    "PlantUnavailable",
    "ProblemFileError",
    "ScenarioError",
    "ServerStartError",
    "SolverConnectionError",
    "SolverError",
    "SolverTimeoutError",
    "TransportUnavailable",
]
