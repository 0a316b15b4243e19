"""`cnmpc-gen serve`: run a built crate's TCP server in the foreground."""

from __future__ import annotations

import signal
import subprocess
import threading

FORWARDED = (signal.SIGINT, signal.SIGTERM)


def serve(argv: list[str], env: dict[str, str]) -> int:
    """Run a crate's server command (argv and environment, from the client's
    :func:`~codegen.runtime.client.server_command`) until it exits; returns its exit status.

    SIGINT / SIGTERM received here are forwarded to the server; a server stopped that way (or
    by a Kill request) gives 0, a server dying of another signal 128 + its number.
    """
    proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL)
    forwarded: list[int] = []

    def forward(signum: int, _frame: object) -> None:
        forwarded.append(signum)
        if proc.poll() is None:
            proc.send_signal(signum)

    main_thread = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, forward) for s in FORWARDED} if main_thread else {}
    try:
        while True:
            try:
                code = proc.wait()
                break
            except KeyboardInterrupt:  # a handler installed by someone else
                forward(signal.SIGINT, None)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if code < 0:
        return 0 if -code in forwarded else 128 - code
    return code
