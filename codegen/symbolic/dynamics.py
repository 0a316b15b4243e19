"""The MAV model of docs/model.md, symbolically (CasADi SX) and numerically (NumPy).

The NumPy version is independent of CasADi on purpose: the simulator's plant and the tests'
cost and violation checks use it, so they never trust the code they are checking.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from codegen.spec.models import ModelSpec


def attitude_trig_sx(x: ca.SX) -> ca.SX:
    """(sin phi, cos phi, sin theta, cos theta) of state x: the only transcendental part of f."""
    phi, theta = x[6], x[7]
    return ca.vertcat(ca.sin(phi), ca.cos(phi), ca.sin(theta), ca.cos(theta))


def continuous_sx(
    x: ca.SX, u: ca.SX, m: ModelSpec, d: ca.SX | None = None, trig: ca.SX | None = None
) -> ca.SX:
    """x' = f(x, u, d) for one agent (yaw-compensated world frame, yaw = 0); d (3) is the
    acceleration offset of the disturbance block, added to v' (None: no offset). `trig`: the
    values of :func:`attitude_trig_sx` to use instead of computing them (a symbol, for a
    kernel that receives them; None: sin and cos of x's attitude)."""
    vx, vy, vz, phi, theta = x[3], x[4], x[5], x[6], x[7]
    thrust, phi_ref, theta_ref = u[0], u[1], u[2]
    ax, ay, az = m.damping
    s_phi, c_phi, s_theta, c_theta = ca.vertsplit(attitude_trig_sx(x) if trig is None else trig, 1)
    acc = [
        c_phi * s_theta * thrust - ax * vx,
        -s_phi * thrust - ay * vy,
        c_phi * c_theta * thrust - m.g - az * vz,
    ]
    if d is not None:
        acc = [a + d[k] for k, a in enumerate(acc)]
    return ca.vertcat(
        vx,
        vy,
        vz,
        *acc,
        (m.K_phi * phi_ref - phi) / m.tau_phi,
        (m.K_theta * theta_ref - theta) / m.tau_theta,
    )


def euler_sx(
    x: ca.SX,
    u: ca.SX,
    m: ModelSpec,
    ts: float,
    d: ca.SX | None = None,
    trig: ca.SX | None = None,
) -> ca.SX:
    """One forward-Euler step of length ts (`trig`: see :func:`continuous_sx`)."""
    return x + ts * continuous_sx(x, u, m, d, trig)


def steady_state_sx(d: ca.SX, m: ModelSpec) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(T, phi, theta) that hold an agent at rest against the acceleration offset d.

    At v = 0 and settled attitude, v' = 0 needs the thrust vector
    R(phi, theta) [0, 0, T] = [-dx, -dy, g - dz]: T is its norm, sin(phi) = dy / T and
    theta = atan2(-dx, g - dz). With d = 0 this is hover (g, 0, 0).
    """
    fx, fy, fz = -d[0], -d[1], m.g - d[2]
    thrust = ca.sqrt(fx * fx + fy * fy + fz * fz)
    return thrust, ca.asin(-fy / thrust), ca.atan2(fx, fz)


def continuous_np(x: np.ndarray, u: np.ndarray, m: ModelSpec, d: np.ndarray | None = None):
    """x' = f(x, u, d), vectorised over leading axes: x (..., 8), u (..., 3), d (..., 3)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    vx, vy, vz, phi, theta = (x[..., k] for k in range(3, 8))
    thrust, phi_ref, theta_ref = u[..., 0], u[..., 1], u[..., 2]
    ax, ay, az = m.damping
    dd = np.zeros(3) if d is None else np.asarray(d, dtype=float)
    return np.stack(
        np.broadcast_arrays(
            vx,
            vy,
            vz,
            np.cos(phi) * np.sin(theta) * thrust - ax * vx + dd[..., 0],
            -np.sin(phi) * thrust - ay * vy + dd[..., 1],
            np.cos(phi) * np.cos(theta) * thrust - m.g - az * vz + dd[..., 2],
            (m.K_phi * phi_ref - phi) / m.tau_phi,
            (m.K_theta * theta_ref - theta) / m.tau_theta,
        ),
        axis=-1,
    )


def steady_state_np(d: np.ndarray, m: ModelSpec) -> np.ndarray:
    """NumPy twin of :func:`steady_state_sx`: (..., 3) offsets d -> (..., 3) (T, phi, theta)."""
    d = np.asarray(d, dtype=float)
    fx, fy, fz = -d[..., 0], -d[..., 1], m.g - d[..., 2]
    thrust = np.sqrt(fx * fx + fy * fy + fz * fz)
    return np.stack([thrust, np.arcsin(-fy / thrust), np.arctan2(fx, fz)], axis=-1)


def euler_np(
    x: np.ndarray, u: np.ndarray, m: ModelSpec, ts: float, d: np.ndarray | None = None
) -> np.ndarray:
    """One forward-Euler step, NumPy."""
    return np.asarray(x, dtype=float) + ts * continuous_np(x, u, m, d)


def rollout_np(
    x0: np.ndarray, inputs: np.ndarray, m: ModelSpec, ts: float, d: np.ndarray | None = None
) -> np.ndarray:
    """Predicted states (N+1, Na, 8) from x0 (Na, 8), inputs (N, Na, 3) and the constant
    disturbance estimate d (Na, 3) (None: zero)."""
    xs = [np.asarray(x0, dtype=float)]
    for u in np.asarray(inputs, dtype=float):
        xs.append(euler_np(xs[-1], u, m, ts, d))
    return np.stack(xs)
