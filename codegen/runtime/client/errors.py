"""The client's exception classes (the client is vendored into crates, so they live here;
``codegen.errors`` re-exports them)."""

from __future__ import annotations


class SolverError(Exception):
    """The server refused a request or the solver failed: OpEn-style `code` and `message`."""

    def __init__(self, code: int, message: str):
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message


class SolverConnectionError(ConnectionError):
    """No connection, a broken connection, or an answer that is not the protocol's."""


class SolverTimeoutError(SolverConnectionError, TimeoutError):
    """No (complete) answer within the timeout."""


class FallbackExhaustedError(RuntimeError):
    """No usable solution for a whole horizon: the fallback plan has no input left for `step`.
    `last_good_step` is the step of the last plan (None: there never was one); `cause` the last
    failure (also chained as ``__cause__``)."""

    def __init__(
        self,
        message: str,
        step: int,
        last_good_step: int | None,
        cause: BaseException | None = None,
    ):
        super().__init__(message)
        self.step, self.last_good_step, self.cause = step, last_good_step, cause


class ServerStartError(RuntimeError):
    """The server binary could not be started or did not answer in time (`stderr` attached)."""

    def __init__(self, message: str, stderr: str = ""):
        super().__init__(message + (f"\nserver stderr:\n{stderr.rstrip()}" if stderr else ""))
        self.stderr = stderr
