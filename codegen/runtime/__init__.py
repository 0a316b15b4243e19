"""Runtime: every way of reaching a built crate's solver, behind one client :class:`Solver`.

A transport answers the request dicts of docs/protocol.md (Ping / Run / Kill); the client's
``Solver`` does the argument checks, packing and the one result type ``Solution``:

- ``tcp``: the crate's server, started and reached over one persistent connection (deployment);
- ``tcp-oneshot``: the same server, OpEn's one-shot framing;
- ``inproc``: the crate's C ABI in this process (:mod:`codegen.runtime.inproc`);
- ``stdin``: the crate's ``solve-stdin`` binary (:mod:`codegen.runtime.stdin`).

    with open_solver("inproc", "generated/formation_4") as s:
        sol = s.solve_raw(p)
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from codegen.errors import TransportUnavailable
from codegen.runtime.client import Solver, read_manifest

__all__ = ["TRANSPORTS", "TransportUnavailable", "cold_guess", "open_solver"]

#: The kinds :func:`open_solver` knows.
TRANSPORTS = ("tcp", "tcp-oneshot", "inproc", "stdin")


def cold_guess(manifest: Mapping[str, Any]) -> np.ndarray:
    """The crate's cold-start z (``cold_start`` of its lib.rs): the hover input reference
    (``inputs.reference``, default [g, 0, 0]) clamped into the input bounds, for every agent
    and step. `manifest`: the manifest (a dict or a ``codegen.backend.manifest.Manifest``)."""
    inputs = manifest["spec"]["inputs"]
    ref = inputs["reference"] or [manifest["spec"]["model"]["g"], 0.0, 0.0]
    u = np.clip(np.asarray(ref, float), inputs["min"], inputs["max"])
    return np.tile(u, manifest["n_z"] // len(u))


def open_solver(kind: str, crate_dir: str | os.PathLike, **kw: Any) -> Solver:
    """A Solver on the crate built in `crate_dir`, reached through transport `kind` (one of
    :data:`TRANSPORTS`). `kw` go to the transport: ``Solver.start`` options for tcp /
    tcp-oneshot, ``max_time_ms`` for inproc, ``no_time_limit`` for stdin; ``threads`` (the
    solver's threads; None: the build's default) for every kind. Close it (or use ``with``)
    to stop a server or subprocess it started."""
    kw = {k: v for k, v in kw.items() if not (k == "threads" and v is None)}
    if kind == "tcp":
        return Solver.start(crate_dir, **kw)
    if kind == "tcp-oneshot":
        return Solver.start(crate_dir, compat=True, **kw)
    if kind == "inproc":
        try:
            from codegen.runtime.inproc import InProcessTransport
        except ImportError as e:
            raise TransportUnavailable(f"the inproc transport is not available ({e})") from e
        transport: Any = InProcessTransport(crate_dir, **kw)
    elif kind == "stdin":
        from codegen.runtime.stdin import StdinTransport

        transport = StdinTransport(crate_dir, **kw)
    else:
        raise ValueError(f"unknown transport {kind!r} (one of: {', '.join(TRANSPORTS)})")
    try:
        return Solver(transport, manifest=read_manifest(crate_dir))
    except BaseException:
        transport.close()
        raise
