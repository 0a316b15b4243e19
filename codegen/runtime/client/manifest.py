"""What the client reads from a built crate: its manifest.json, its server binary and the sizes
of its problem (:class:`Dimensions`)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Environment variable the server reads its token from (keeps it out of the process list).
TOKEN_ENV = "CNMPC_SERVER_TOKEN"
BUILD_HINT = "build the crate first: cnmpc-gen build PROBLEM.yaml --out {crate}"
MANIFEST_NAME = "manifest.json"
#: Keys every manifest of a built crate has (codegen.backend.manifest writes it).
MANIFEST_KEYS = ("name", "agents", "horizon", "n_z", "n_p", "problem_hash", "binaries")


def read_manifest(crate_dir: str | os.PathLike) -> dict:
    """CRATE_DIR/manifest.json as a dict; FileNotFoundError naming the build command,
    ValueError when it is not a manifest (broken JSON, a key of :data:`MANIFEST_KEYS`
    missing)."""
    path = Path(crate_dir) / MANIFEST_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} not found: {crate_dir} is not a built crate; "
            + BUILD_HINT.format(crate=crate_dir)
        ) from None
    data = json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a cnmpc-gen manifest")
    for key in MANIFEST_KEYS:
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r}")
    return data


def server_binary(crate_dir: str | os.PathLike, manifest: Mapping | None = None) -> Path:
    """Absolute path of the crate's server binary; FileNotFoundError if it is not built."""
    man = read_manifest(crate_dir) if manifest is None else manifest
    rel = (man.get("server") or {}).get("binary") or man["binaries"]["server"]
    exe = (Path(crate_dir) / rel).resolve()
    if not exe.is_file():
        raise FileNotFoundError(
            f"server binary {exe} is missing; " + BUILD_HINT.format(crate=crate_dir)
        )
    return exe


def server_command(
    crate_dir: str | os.PathLike,
    ip: str | None = None,
    port: int | None = None,
    token: str | None = None,
    args: Sequence[str] = (),
) -> tuple[list[str], dict[str, str]]:
    """(argv, environment) that run the crate's server; None keeps the build's default.

    The token goes into the environment (``CNMPC_SERVER_TOKEN``), not onto the command line.
    """
    argv = [str(server_binary(crate_dir))]
    if ip is not None:
        argv += ["--ip", str(ip)]
    if port is not None:
        argv += ["--port", str(int(port))]
    argv += [str(a) for a in args]
    env = dict(os.environ)
    if token is not None:
        if not token:
            raise ValueError("token must not be empty")
        env[TOKEN_ENV] = token
    return argv, env


@dataclass(frozen=True)
class Dimensions:
    """Sizes and parameter offsets of one build, from its manifest: the counts and offsets at
    its top level, the values per row from the shapes of the parameter blocks in `layout`
    (x0 (Na, nx), u_prev (Na, nu), obstacles (M, no), disturbance (Na, nd), obstacle_velocity
    (M, nv)); `trajectory`: p has a reference_trajectory block (N+1, Na, nx); `ts` the
    sampling time (s) and `hover` the input an inactive agent is held at (the build's
    ``inputs.reference``, default (g, 0, 0), clamped into the input bounds, as the crate's
    cold start), None when the manifest does not say."""

    agents: int
    horizon: int
    capacity: int
    n_z: int
    n_p: int
    n_f: int
    p_offsets: Mapping[str, int]
    nx: int  #: states per agent
    nu: int  #: inputs per agent
    no: int  #: values per obstacle row (ox, oy, oz, r, l)
    nd: int | None  #: disturbance values per agent (None: the build has no disturbance block)
    nv: int | None = None  #: velocity values per obstacle slot (None: no obstacle_velocity block)
    trajectory: bool = False  #: p ends with a reference window (reference.kind: trajectory)
    ts: float | None = None  #: sampling time Ts (s)
    hover: tuple[float, ...] | None = None  #: the hover input (see the class)

    @classmethod
    def from_manifest(cls, man: Mapping[str, Any]) -> Dimensions:
        blocks = man["layout"]["p"]
        shapes = {b["name"]: b["shape"] for b in blocks}
        nd, nv = shapes.get("disturbance"), shapes.get("obstacle_velocity")
        return cls(
            man["agents"],
            man["horizon"],
            man["obstacle_capacity"],
            man["n_z"],
            man["n_p"],
            man["n_f"],
            {b["name"]: b["offset"] for b in blocks},
            nx=shapes["x0"][1],
            nu=shapes["u_prev"][1],
            no=shapes["obstacles"][1],
            nd=None if nd is None else nd[1],
            nv=None if nv is None else nv[1],
            trajectory="reference_trajectory" in shapes,
            ts=None if man.get("ts") is None else float(man["ts"]),
            hover=hover_input(man),
        )


def hover_input(man: Mapping[str, Any]) -> tuple[float, ...] | None:
    """The crate's hover input from a manifest's spec: ``inputs.reference`` (None: (g, 0, 0))
    clamped into ``inputs.min`` / ``inputs.max``; None without them."""
    spec = man.get("spec") or {}
    g = (spec.get("model") or {}).get("g")
    inputs = spec.get("inputs") or {}
    ref = inputs.get("reference") or (None if g is None else [g, 0.0, 0.0])
    if ref is None:
        return None
    lo = inputs.get("min") or [-math.inf] * len(ref)
    hi = inputs.get("max") or [math.inf] * len(ref)
    return tuple(min(max(float(v), a), b) for v, a, b in zip(ref, lo, hi, strict=True))
