"""PX4 flight logs (ULog, read with pyulog) as identification samples (docs/plant.md, "From a
PX4 flight to a problem file"). One file is one vehicle, one agent.

Topics read: ``vehicle_local_position`` (x, y, z, vx, vy, vz; samples whose ``xy_valid``,
``z_valid``, ``v_xy_valid`` or ``v_z_valid`` is false are dropped, the data split where
``xy_reset_counter`` or ``vxy_reset_counter`` changes), ``vehicle_attitude`` (``q``, FRD body
to NED; split where ``quat_reset_counter`` changes), ``vehicle_attitude_setpoint`` (``q_d``;
``thrust_body[2]``, or ``thrust`` in older logs), ``vehicle_land_detected`` (``landed``:
airborne samples only) and the hover thrust: the caller's, else ``hover_thrust_estimate``
where ``valid``, else the parameter ``MPC_THR_HOVER``.

Conversions, onto one time base at ``ts`` (states interpolated linearly, the attitude by
normalised quaternion interpolation; inputs held from the last setpoint at or before a
sample, as in the CSV format):

- z = -z_NED; positions (unused by the fit) in one fixed frame (x north, y west, z up);
- velocities at samples k and k+1 rotated into the heading frame of sample k (x forward,
  y left): :attr:`Flight.x_next` holds the k+1 side;
- phi = roll_FRD, theta = -pitch_FRD (ZYX Euler angles), attitude and setpoint alike;
- T = g |thrust| / hover_thrust (thrust linear in the normalised command).

Every refusal is an :class:`codegen.errors.IdentificationError` naming the file and the
reason: a missing topic or field, a vehicle that never leaves the ground, too few airborne
samples, a hover thrust unknown or not in (0, 1).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from codegen.errors import IdentificationError
from codegen.identify.samples import MIN_TRANSITIONS, Flight

INSTALL_HINT = "pip install 'cnmpc-gen[px4]'"
POSITION = "vehicle_local_position"
ATTITUDE = "vehicle_attitude"
SETPOINT = "vehicle_attitude_setpoint"
LANDED = "vehicle_land_detected"
HOVER = "hover_thrust_estimate"
HOVER_PARAM = "MPC_THR_HOVER"
POSITION_FIELDS = ("x", "y", "z", "vx", "vy", "vz")
VALID_FIELDS = ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid")
POSITION_RESETS = ("xy_reset_counter", "vxy_reset_counter")
QUAT = tuple(f"q[{i}]" for i in range(4))
QUAT_D = tuple(f"q_d[{i}]" for i in range(4))
#: a gap in a state topic longer than this splits the data (no interpolation across it), s
MAX_GAP_S = 0.5


def _open(path: Path) -> Any:
    try:
        from pyulog import ULog
    except ImportError as e:
        raise IdentificationError(
            f"{path}: reading a ULog needs pyulog: {INSTALL_HINT} ({e})"
        ) from e
    topics = [POSITION, ATTITUDE, SETPOINT, LANDED, HOVER]
    try:
        return ULog(str(path), topics)
    except Exception as e:  # pyulog raises bare exceptions on a corrupt file
        raise IdentificationError(f"{path}: not a readable ULog file ({e})") from e


class _Log:
    """Topic and field look-ups of one parsed file, with errors naming what is missing."""

    def __init__(self, path: Path, ulog: Any) -> None:
        self.path = path
        self.ulog = ulog
        self.data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}

    def has(self, topic: str) -> bool:
        return topic in self.data and len(self.data[topic]["timestamp"]) > 0

    def topic(self, topic: str, why: str) -> dict[str, np.ndarray]:
        if not self.has(topic):
            raise IdentificationError(f"{self.path}: no topic {topic} in the log ({why})")
        return self.data[topic]

    def field(self, topic: str, name: str, why: str) -> np.ndarray:
        d = self.topic(topic, why)
        if name not in d:
            raise IdentificationError(f"{self.path}: topic {topic} has no field {name} ({why})")
        return np.asarray(d[name])

    def quaternion(self, topic: str, names: Sequence[str], why: str) -> np.ndarray:
        return np.column_stack([self.field(topic, n, why).astype(float) for n in names])

    def time(self, topic: str, why: str) -> np.ndarray:
        return self.field(topic, "timestamp", why).astype(np.int64)


# --------------------------------------------------------------------------- conversions


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (N, 3) of quaternions (N, 4) [w, x, y, z] (FRD body to NED)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def heading_velocity(v_ned: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """NED velocities (N, 3) in the heading frames of yaws (N,): x forward, y left, z up."""
    c, s = np.cos(yaw), np.sin(yaw)
    forward = c * v_ned[:, 0] + s * v_ned[:, 1]
    right = -s * v_ned[:, 0] + c * v_ned[:, 1]
    return np.column_stack([forward, -right, -v_ned[:, 2]])


def _segments(t: np.ndarray, ok: np.ndarray, counters: Sequence[np.ndarray]) -> np.ndarray:
    """A segment id per sample (-1: dropped): a new id at every counter change or gap."""
    new = np.zeros(len(t), bool)
    new[0] = True
    for c in counters:
        new[1:] |= np.diff(c.astype(np.int64)) != 0
    new[1:] |= np.diff(t) > MAX_GAP_S * 1e6
    new[1:] |= ok[1:] & ~ok[:-1]
    seg = np.cumsum(new)
    return np.where(ok, seg, -1)


def _bracket(t: np.ndarray, seg: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, ...]:
    """For each grid time: the samples i, i+1 around it, the weight of i+1, and the segment
    (-1 where the two samples are not in one valid segment)."""
    i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
    j = np.minimum(i + 1, len(t) - 1)
    span = (t[j] - t[i]).astype(float)
    w = np.where(span > 0, (grid - t[i]) / np.where(span > 0, span, 1.0), 0.0)
    exact = grid == t[i]
    inside = (grid >= t[0]) & (exact | ((grid < t[j]) & (seg[i] == seg[j])))
    return i, j, w, np.where(inside & (seg[i] >= 0), seg[i], -1)


def _held(t: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Index of the last sample at or before each grid time (-1: none yet)."""
    return np.searchsorted(t, grid, side="right") - 1


# --------------------------------------------------------------------------- topics


def _position(log: _Log, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    why = "the positions and velocities"
    t = log.time(POSITION, why)
    vals = np.column_stack([log.field(POSITION, n, why).astype(float) for n in POSITION_FIELDS])
    ok = np.logical_and.reduce([log.field(POSITION, n, why) != 0 for n in VALID_FIELDS])
    resets = [log.field(POSITION, n, why) for n in POSITION_RESETS]
    i, j, w, seg = _bracket(t, _segments(t, ok, resets), grid)
    return vals[i] + w[:, None] * (vals[j] - vals[i]), seg


def _attitude(log: _Log, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    why = "the attitude"
    t = log.time(ATTITUDE, why)
    q = log.quaternion(ATTITUDE, QUAT, why)
    reset = log.field(ATTITUDE, "quat_reset_counter", why)
    ok = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 0.5)
    i, j, w, seg = _bracket(t, _segments(t, ok, [reset]), grid)
    qj = q[j] * np.sign(np.sum(q[i] * q[j], axis=1) + 1e-300)[:, None]  # same hemisphere
    qg = q[i] + w[:, None] * (qj - q[i])
    return euler_zyx(qg / np.linalg.norm(qg, axis=1)[:, None]), seg


def _setpoint(log: _Log, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Held roll, pitch references and |normalised thrust| at the grid; a has-one mask."""
    why = "the roll and pitch references and the thrust"
    t = log.time(SETPOINT, why)
    q_d = log.quaternion(SETPOINT, QUAT_D, why)
    d = log.topic(SETPOINT, why)
    if "thrust_body[2]" in d:
        thrust = np.abs(np.asarray(d["thrust_body[2]"], float))
    elif "thrust" in d:
        thrust = np.abs(np.asarray(d["thrust"], float))
    else:
        raise IdentificationError(
            f"{log.path}: topic {SETPOINT} has no field thrust_body[2] (nor thrust, as in "
            f"older logs) ({why})"
        )
    k = _held(t, grid)
    has = k >= 0
    k = np.maximum(k, 0)
    return euler_zyx(q_d)[k], thrust[k], has


def _airborne(log: _Log, grid: np.ndarray) -> np.ndarray:
    why = "which samples are airborne"
    t = log.time(LANDED, why)
    landed = log.field(LANDED, "landed", why) != 0
    if landed.all():
        raise IdentificationError(
            f"{log.path}: the vehicle never leaves the ground ({LANDED}.landed is true in "
            f"all {len(landed)} samples)"
        )
    k = _held(t, grid)
    return (k >= 0) & ~landed[np.maximum(k, 0)]


def _in_unit(value: float, what: str, path: Path) -> float:
    if not np.isfinite(value) or not 0.0 < value < 1.0:
        raise IdentificationError(
            f"{path}: hover thrust {value:g} from {what} is not in (0, 1) (the normalised "
            "thrust that holds the vehicle in hover)"
        )
    return float(value)


def hover_thrust(log: _Log, grid: np.ndarray, given: float | None) -> np.ndarray:
    """The hover thrust at each grid time (NaN: unknown there): ``given``, else the last
    valid ``hover_thrust_estimate``, else ``MPC_THR_HOVER``."""
    if given is not None:
        return np.full(len(grid), _in_unit(given, "--hover-thrust", log.path))
    param = log.ulog.initial_parameters.get(HOVER_PARAM)
    fallback = np.nan if param is None else _in_unit(param, f"parameter {HOVER_PARAM}", log.path)
    out = np.full(len(grid), fallback)
    if log.has(HOVER):
        why = "the hover thrust estimate"
        valid = log.field(HOVER, "valid", why) != 0
        t = log.time(HOVER, why)[valid]
        est = log.field(HOVER, "hover_thrust", why).astype(float)[valid]
        bad = np.flatnonzero(~((est > 0) & (est < 1)))
        if bad.size:
            k0 = int(bad[0])
            _in_unit(est[k0], f"{HOVER}.hover_thrust (t = {t[k0] * 1e-6:.3f} s)", log.path)
        k = _held(t, grid)
        out = np.where(k >= 0, est[np.maximum(k, 0)], out)
    if not np.isfinite(out).any():
        raise IdentificationError(
            f"{log.path}: the hover thrust is unknown (no valid {HOVER} sample and no "
            f"parameter {HOVER_PARAM}); give it with --hover-thrust"
        )
    return out


# --------------------------------------------------------------------------- samples


def _runs(mask: np.ndarray, keys: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of maximal runs of grid points where ``mask`` holds and ``keys`` (one
    row per point) stay the same."""
    change = np.ones(len(mask), bool)
    change[1:] = (keys[1:] != keys[:-1]).any(axis=1) | ~mask[:-1]
    starts = np.flatnonzero(mask & change)
    out = []
    for s in starts:
        e = s + 1
        while e < len(mask) and mask[e] and not change[e]:
            e += 1
        out.append((int(s), int(e)))
    return out


def read_ulog(
    path: str | Path, agent: int, ts: float, g: float, hover: float | None = None
) -> list[Flight]:
    """The airborne, valid stretches of one ULog as flights of ``agent`` sampled every
    ``ts`` s."""
    p = Path(path)
    log = _Log(p, _open(p))
    for topic, why in (
        (POSITION, "the positions and velocities"),
        (ATTITUDE, "the attitude"),
        (SETPOINT, "the roll and pitch references and the thrust"),
        (LANDED, "which samples are airborne"),
    ):
        log.topic(topic, why)
    step = int(round(ts * 1e6))
    t0 = max(int(log.time(n, "")[0]) for n in (POSITION, ATTITUDE, SETPOINT))
    t1 = min(int(log.time(n, "")[-1]) for n in (POSITION, ATTITUDE))
    grid = t0 + step * np.arange(max(0, (t1 - t0) // step + 1), dtype=np.int64)
    pos, pseg = _position(log, grid)
    att, aseg = _attitude(log, grid)
    ref, thrust, has_sp = _setpoint(log, grid)
    air = _airborne(log, grid)
    hov = hover_thrust(log, grid, hover)
    mask = (pseg >= 0) & (aseg >= 0) & has_sp & air & np.isfinite(hov)
    runs = [r for r in _runs(mask, np.column_stack([pseg, aseg])) if r[1] - r[0] >= 2]
    n = sum(e - s - 1 for s, e in runs)
    if n < MIN_TRANSITIONS:
        raise IdentificationError(
            f"{p}: too few airborne samples: {n} transitions at Ts = {ts:g} s with valid "
            f"position, velocity, attitude, setpoint and hover thrust while not landed "
            f"({int(air.sum())} airborne grid points of {len(grid)}), need at least "
            f"{MIN_TRANSITIONS}"
        )
    flights = []
    for s, e in runs:
        yaw = att[s:e, 2]
        v = heading_velocity(pos[s:e, 3:6], yaw)
        v_next = heading_velocity(pos[s + 1 : e, 3:6], yaw[:-1])
        xyz = np.column_stack([pos[s:e, 0], -pos[s:e, 1], -pos[s:e, 2]])
        x = np.column_stack([xyz, v, att[s:e, 0], -att[s:e, 1]])
        x_next = x[1:].copy()
        x_next[:, 3:6] = v_next
        u = np.column_stack([g * thrust[s:e] / hov[s:e], ref[s:e, 0], -ref[s:e, 1]])
        flights.append(Flight(agent, grid[s:e] * 1e-6, x, u, x_next=x_next))
    return flights


def read_ulogs(
    paths: Sequence[str | Path], ts: float, g: float, hover: float | None = None
) -> list[Flight]:
    """Flights of several ULogs, file i being agent i."""
    return [f for a, p in enumerate(paths) for f in read_ulog(p, a, ts, g, hover)]


__all__ = ["INSTALL_HINT", "euler_zyx", "heading_velocity", "read_ulog", "read_ulogs"]
