"""A flight of the prediction model written as a PX4 ULog (tests/support/ulog_writer.py), the
way PX4 logs it: NED world frame, FRD body frame, attitude as a quaternion (w, x, y, z) from
FRD to NED, normalised thrust. The inverse of codegen/identify/ulog.py, written from PX4's
message definitions (msg/*.msg) and the model's conventions (docs/model.md), not from it.

``px4_topics`` gives the topics as field -> array mappings, which a test may edit (drop a
topic or a field, mark samples invalid, bump a reset counter) before ``write_px4``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .ulog_writer import ULogWriter

Topics = dict[str, dict[str, np.ndarray]]

#: C types of the fields written (others are float), per PX4's msg definitions
TYPES = {
    "timestamp_sample": "uint64_t",
    "xy_valid": "bool",
    "z_valid": "bool",
    "v_xy_valid": "bool",
    "v_z_valid": "bool",
    "xy_reset_counter": "uint8_t",
    "z_reset_counter": "uint8_t",
    "vxy_reset_counter": "uint8_t",
    "vz_reset_counter": "uint8_t",
    "quat_reset_counter": "uint8_t",
    "reset_integral": "bool",
    "landed": "bool",
    "maybe_landed": "bool",
    "ground_contact": "bool",
    "valid": "bool",
}


def quaternion(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 4) [w, x, y, z] of R = Rz(yaw) Ry(pitch) Rx(roll) (FRD body to NED)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.column_stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def px4_topics(
    t: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    yaw: np.ndarray | None = None,
    *,
    hover: float = 0.5,
    g: float = 9.82,
    boot_s: float = 20.0,
    takeoff_s: float = 0.0,
    hover_estimate: float | None = None,
    old_thrust: bool = False,
) -> Topics:
    """Topics of one vehicle from model samples: times t (K+1,) s from the log's start,
    states x (K+1, 8) with positions and velocities in a fixed frame (x north, y west, z up)
    and phi, theta, inputs u (K, 3) applied from t[k] (logged as the setpoint at t[k]), NED
    yaw (K+1,) (default 0). ``hover``: the normalised thrust that hovers (T = g);
    ``takeoff_s``: landed until then; ``hover_estimate``: also log hover_thrust_estimate
    (valid from the start); ``old_thrust``: the setpoint's ``thrust`` field of older logs."""
    n = len(t)
    yaw = np.zeros(n) if yaw is None else np.asarray(yaw, float)
    ts = (np.round((np.asarray(t) + boot_s) * 1e6)).astype(np.uint64)
    ned_p = np.column_stack([x[:, 0], -x[:, 1], -x[:, 2]])
    ned_v = np.column_stack([x[:, 3], -x[:, 4], -x[:, 5]])
    ones, zeros = np.ones(n, bool), np.zeros(n, np.uint8)
    pos = {"timestamp": ts, "timestamp_sample": ts}
    pos |= {k: ones for k in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid")}
    pos |= {"x": ned_p[:, 0], "y": ned_p[:, 1], "z": ned_p[:, 2]}
    pos |= {"delta_xy": np.zeros((n, 2)), "xy_reset_counter": zeros}
    pos |= {"delta_z": np.zeros(n), "z_reset_counter": zeros}
    pos |= {"vx": ned_v[:, 0], "vy": ned_v[:, 1], "vz": ned_v[:, 2], "z_deriv": ned_v[:, 2]}
    pos |= {"delta_vxy": np.zeros((n, 2)), "vxy_reset_counter": zeros}
    pos |= {"delta_vz": np.zeros(n), "vz_reset_counter": zeros, "heading": yaw}
    # model: phi = roll_FRD, theta = -pitch_FRD
    att = {"timestamp": ts, "timestamp_sample": ts, "q": quaternion(x[:, 6], -x[:, 7], yaw)}
    att |= {"delta_q_reset": np.tile([1.0, 0, 0, 0], (n, 1)), "quat_reset_counter": zeros}
    k = n - 1
    sp: dict[str, np.ndarray] = {"timestamp": ts[:k], "yaw_sp_move_rate": np.zeros(k)}
    sp["q_d"] = quaternion(u[:, 1], -u[:, 2], yaw[:k])
    thrust = -u[:, 0] * hover / g  # FRD: up is -z
    if old_thrust:
        sp["thrust"] = -thrust
    else:
        sp["thrust_body"] = np.column_stack([np.zeros(k), np.zeros(k), thrust])
    sp["reset_integral"] = np.zeros(k, bool)
    land_t = [ts[0]] + ([ts[0] + np.uint64(round(takeoff_s * 1e6))] if takeoff_s > 0 else [])
    landed = np.array([True, False] if takeoff_s > 0 else [False])
    land = {
        "timestamp": np.array(land_t, np.uint64),
        "freefall": np.zeros(len(land_t), bool),
        "ground_contact": np.zeros(len(land_t), bool),
        "maybe_landed": landed,
        "landed": landed,
    }
    topics = {
        "vehicle_local_position": pos,
        "vehicle_attitude": att,
        "vehicle_attitude_setpoint": sp,
        "vehicle_land_detected": land,
    }
    if hover_estimate is not None:
        m = max(1, n // 20)
        topics["hover_thrust_estimate"] = {
            "timestamp": ts[::20][:m],
            "timestamp_sample": ts[::20][:m],
            "hover_thrust": np.full(m, hover_estimate),
            "hover_thrust_var": np.full(m, 1e-4),
            "valid": np.ones(m, bool),
        }
    return topics


def write_px4(
    path: str | Path, topics: Topics, params: dict[str, float | int] | None = None
) -> Path:
    """Write the topics (and parameters, default MPC_THR_HOVER 0.5) as a ULog."""
    w = ULogWriter(start_us=0)
    w.add_info("sys_name", "PX4")
    w.add_info("ver_hw", "SITL")
    w.add_info("ver_sw_release", 0x010F00FF, "uint32_t")
    for name, value in ({"MPC_THR_HOVER": 0.5} if params is None else params).items():
        w.add_parameter(name, value)
    w.add_parameter("SYS_AUTOSTART", 4001)
    for name, data in topics.items():
        w.add_topic(name, data, TYPES)
    return w.write(path)


__all__ = ["TYPES", "px4_topics", "quaternion", "write_px4"]
