"""Who flies a closed loop: the built crate over any transport, or the exact IPOPT baseline.

:func:`open_controller` is the one place a flight's controller is opened (``cnmpc-gen
simulate``, campaigns, the bench, :func:`codegen.sim.loop.simulate` given a transport name);
every controller is a client ``Solver`` (codegen.runtime.client), so the loop, the logs and the
reports never tell them apart.
"""

from __future__ import annotations

import os

from codegen.runtime import TRANSPORTS, open_solver
from codegen.runtime.client import Solver
from codegen.spec.models import ProblemSpec

#: The controllers :func:`open_controller` knows.
CONTROLLERS = ("crate", "ipopt")
#: What ``simulate --controller`` may name besides one controller: both, with the same noise.
BOTH = "both"

__all__ = ["BOTH", "CONTROLLERS", "TRANSPORTS", "open_controller"]


def open_controller(
    spec: ProblemSpec,
    controller: str = "crate",
    *,
    transport: str = "tcp",
    crate_dir: str | os.PathLike | None = None,
    threads: int | None = None,
    baseline_margins: bool = False,
) -> Solver:
    """A Solver flying `spec` (close it, or use ``with``).

    ``crate``: the crate built in `crate_dir` (it must fit `spec`), reached through
    `transport` (one of :data:`codegen.runtime.TRANSPORTS`) with `threads` solver threads
    (None: the build's default; the flight does not depend on it).
    ``ipopt``: the exact optimum of the same OCP (:class:`IpoptTransport`, no crate), on the
    nominal sets (margins 0), or with `baseline_margins` on the problem file's own margins
    (separation and obstacle; with soft margins their hard part and their cost).
    """
    if controller == "crate":
        if crate_dir is None:
            raise ValueError("the crate controller needs a crate_dir")
        return open_solver(transport, crate_dir, threads=threads)
    if controller == "ipopt":
        from codegen.verify.ipopt_controller import IpoptTransport

        if baseline_margins:
            t = IpoptTransport(spec, separation_margin=None, obstacle_margin=spec.obstacles.margin)
        else:
            t = IpoptTransport(spec, separation_margin=0.0, obstacle_margin=0.0)
        return Solver(t, manifest=t.manifest())
    raise ValueError(f"unknown controller {controller!r} (one of: {', '.join(CONTROLLERS)})")
