"""p in the problem's terms: the checks of every parameter block and the flat parameter they
pack into (docs/protocol.md "The parameter"), in plain floats (numpy not needed)."""

from __future__ import annotations

import numbers
from typing import Any

from .arrays import check_finite, checked, flatten, np
from .manifest import Dimensions

#: The parameter blocks this client packs, in the order of p (codegen/spec/layout.py).
KNOWN_BLOCKS = (
    "x0",
    "u_prev",
    "x_ref",
    "obstacles",
    "disturbance",
    "obstacle_velocity",
    "inactive",
    "reference_trajectory",
)
REBUILD = "this crate's parameter has no {block} block (built by an older cnmpc-gen): rebuild it"


def pack(
    d: Dimensions,
    x0: Any,
    u_prev: Any,
    x_ref: Any,
    obstacles: Any = None,
    disturbance: Any = None,
    *,
    obstacle_velocity: Any = None,
    inactive: Any = None,
    reference_trajectory: Any = None,
) -> list[float]:
    """The flat p of one request (the arguments of :meth:`Solver.pack_parameter`); every
    argument is checked before p is built: ValueError naming the argument."""
    extra = sorted(set(d.p_offsets) - set(KNOWN_BLOCKS))
    if extra:
        raise RuntimeError(
            f"parameter blocks {extra} are unknown to this client: use "
            "solve_raw(p) or the client vendored with the crate"
        )
    na, nx = d.agents, d.nx
    blocks = [("x0", checked("x0", x0, (na, nx))[1])]
    blocks.append(("u_prev", checked("u_prev", u_prev, (na, d.nu))[1]))
    window = None
    if reference_trajectory is not None:
        window = reference_window(d, reference_trajectory)
        blocks.append(("reference_trajectory", window))
    if x_ref is None:
        if window is None:
            raise ValueError(
                "x_ref: required (None only together with a reference_trajectory, "
                "whose row N is then sent)"
            )
        blocks.append(("x_ref", window[-na * nx :]))
    else:
        blocks.append(("x_ref", _x_ref(d, x_ref)))
    rows, velocities = _obstacles(d, obstacles)
    blocks.append(("obstacles", rows))
    if obstacle_velocity is not None:
        if velocities is not None:
            raise ValueError(
                "obstacle_velocity: given twice (the obstacle rows carry (vx, vy) too): "
                "pass 5-value obstacle rows with obstacle_velocity=, or 7-value rows alone"
            )
        velocities = _rows(d, "obstacle_velocity", obstacle_velocity, d.nv or 2, "(vx, vy)")
    if velocities is not None:
        if d.nv is None:
            raise ValueError("obstacle_velocity: " + REBUILD.format(block="obstacle_velocity"))
        blocks.append(("obstacle_velocity", velocities[1]))
    if disturbance is not None:
        if d.nd is None:
            raise ValueError("disturbance: " + REBUILD.format(block="disturbance"))
        blocks.append(("disturbance", checked("disturbance", disturbance, (na, d.nd))[1]))
    if inactive is not None:
        if "inactive" not in d.p_offsets:
            raise ValueError("inactive: " + REBUILD.format(block="inactive"))
        blocks.append(("inactive", inactive_flags(na, inactive)))
    p = [0.0] * d.n_p
    for name, vals in blocks:
        off = d.p_offsets[name]
        p[off : off + len(vals)] = vals
    return p


def _x_ref(d: Dimensions, x_ref: Any) -> list[float]:
    na, nx = d.agents, d.nx
    shp, ref = checked("x_ref", x_ref, (na, nx), (na, 3))
    if shp == (na, 3):
        ref = [v for i in range(na) for v in ref[3 * i : 3 * i + 3] + [0.0] * (nx - 3)]
    return ref


def _rows(
    d: Dimensions, name: str, value: Any, width: int, fields: str, wide: int | None = None
) -> tuple[tuple[int, ...], list[float]]:
    """Up to M checked rows of `width` (or `wide`) values: (shape, flat)."""
    m = d.capacity
    shp, rows = flatten(name, value)
    if shp in ((0,), (0, width)):
        shp, rows = (0, width), []
    if len(shp) != 2 or shp[1] not in (width, wide):
        also = f", or of {wide} with the velocity (vx, vy)" if wide else ""
        raise ValueError(
            f"{name}: expected rows of {width} values {fields}{also}, "
            f"shape (k, {width}) with k <= {m}, provided {shp}"
        )
    if shp[0] > m:
        raise ValueError(
            f"{name}: {shp[0]} rows provided, the build has room for {m} (obstacles.capacity)"
        )
    check_finite(name, shp, rows)
    return shp, rows


def _obstacles(
    d: Dimensions, obstacles: Any
) -> tuple[list[float], tuple[tuple[int, ...], list[float]] | None]:
    """The obstacle block's values and, for 7-value rows, the velocity rows (else None)."""
    if obstacles is None:
        return [], None
    no = d.no
    shp, rows = _rows(d, "obstacles", obstacles, no, "(ox, oy, oz, r, l)", no + (d.nv or 2))
    w = shp[1]
    for k in range(shp[0]):
        r, h = rows[w * k + 3], rows[w * k + 4]
        if r < 0 or h < 0:
            raise ValueError(
                f"obstacles[{k}]: radius and height must be >= 0, provided r = {r!r}, l = {h!r}"
            )
    if w == no:
        return rows, None
    k = shp[0]
    cyl = [v for i in range(k) for v in rows[w * i : w * i + no]]
    vel = [v for i in range(k) for v in rows[w * i + no : w * (i + 1)]]
    return cyl, ((k, w - no), vel)


def inactive_flags(agents: int, inactive: Any) -> list[float]:
    """The inactive block: one 0 (active) or 1 (inactive) per agent, from numbers or bools;
    ValueError naming the agent and the value otherwise."""
    if np is not None and isinstance(inactive, np.ndarray) and inactive.ndim != 1:
        raise ValueError(f"inactive: expected shape ({agents},), provided {inactive.shape}")
    if isinstance(inactive, (str, bytes)):
        raise ValueError(f"inactive: expected {agents} flags, found {type(inactive).__name__}")
    try:
        items = list(inactive)
    except TypeError:
        raise ValueError(
            f"inactive: expected {agents} flags (0/1 or bools), found {type(inactive).__name__}"
        ) from None
    if len(items) != agents:
        raise ValueError(
            f"inactive: expected shape ({agents},), one flag per agent, provided {len(items)}"
        )
    flags = []
    for i, v in enumerate(items):
        if isinstance(v, bool) or (np is not None and isinstance(v, np.bool_)):
            flags.append(1.0 if v else 0.0)
        elif isinstance(v, numbers.Real) and float(v) in (0.0, 1.0):
            flags.append(float(v))
        else:
            raise ValueError(
                f"inactive[{i}] = {v!r:.40}: agent {i}'s flag must be 0 (active) or "
                "1 (inactive), or a bool"
            )
    return flags


def reference_window(d: Dimensions, window: Any) -> list[float]:
    """The reference_trajectory block from (N+1, Na, nx) states or (N+1, Na, 3) positions;
    for positions the velocities are their central differences over Ts (one-sided at both
    ends, as numpy.gradient), the attitude 0."""
    if not d.trajectory:
        raise ValueError(
            "reference_trajectory: this crate was built for a setpoint reference "
            "(reference.kind: setpoint; no reference_trajectory block in p): send x_ref, "
            "or rebuild with reference.kind: trajectory"
        )
    rows, na, nx = d.horizon + 1, d.agents, d.nx
    shp, flat = checked("reference_trajectory", window, (rows, na, nx), (rows, na, 3))
    if shp[2] == nx:
        return flat
    if d.ts is None:
        raise ValueError(
            "reference_trajectory: positions need the sampling time Ts for their velocities, "
            "and the manifest has no ts: pass (N+1, Na, 8) states"
        )
    ts = float(d.ts)

    def at(j: int, i: int) -> list[float]:
        return flat[3 * (j * na + i) : 3 * (j * na + i) + 3]

    out: list[float] = []
    for j in range(rows):
        lo, hi = max(j - 1, 0), min(j + 1, rows - 1)  # one-sided at the ends
        dt = ts if hi - lo == 1 else 2.0 * ts
        for i in range(na):
            vel = [(b - a) / dt for a, b in zip(at(lo, i), at(hi, i), strict=True)]
            out += at(j, i) + vel + [0.0] * (nx - 6)
    check_finite("reference_trajectory", (rows, na, nx), out)
    return out
