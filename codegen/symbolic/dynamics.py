"""The MAV model of docs/model.md, symbolically (CasADi SX) and numerically (NumPy).

The NumPy version is independent of CasADi on purpose: the simulator's plant and the tests'
cost and violation checks use it, so they never trust the code they are checking.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from codegen.spec.models import ModelSpec


def continuous_sx(x: ca.SX, u: ca.SX, m: ModelSpec) -> ca.SX:
    """x' = f(x, u) for one agent (yaw-compensated world frame, yaw = 0)."""
    vx, vy, vz, phi, theta = x[3], x[4], x[5], x[6], x[7]
    thrust, phi_ref, theta_ref = u[0], u[1], u[2]
    ax, ay, az = m.damping
    return ca.vertcat(
        vx,
        vy,
        vz,
        ca.cos(phi) * ca.sin(theta) * thrust - ax * vx,
        -ca.sin(phi) * thrust - ay * vy,
        ca.cos(phi) * ca.cos(theta) * thrust - m.g - az * vz,
        (m.K_phi * phi_ref - phi) / m.tau_phi,
        (m.K_theta * theta_ref - theta) / m.tau_theta,
    )


def euler_sx(x: ca.SX, u: ca.SX, m: ModelSpec, ts: float) -> ca.SX:
    """One forward-Euler step of length ts."""
    return x + ts * continuous_sx(x, u, m)


def continuous_np(x: np.ndarray, u: np.ndarray, m: ModelSpec) -> np.ndarray:
    """x' = f(x, u), vectorised over leading axes: x (..., 8), u (..., 3)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    vx, vy, vz, phi, theta = (x[..., k] for k in range(3, 8))
    thrust, phi_ref, theta_ref = u[..., 0], u[..., 1], u[..., 2]
    ax, ay, az = m.damping
    return np.stack(
        [
            vx,
            vy,
            vz,
            np.cos(phi) * np.sin(theta) * thrust - ax * vx,
            -np.sin(phi) * thrust - ay * vy,
            np.cos(phi) * np.cos(theta) * thrust - m.g - az * vz,
            (m.K_phi * phi_ref - phi) / m.tau_phi,
            (m.K_theta * theta_ref - theta) / m.tau_theta,
        ],
        axis=-1,
    )


def euler_np(x: np.ndarray, u: np.ndarray, m: ModelSpec, ts: float) -> np.ndarray:
    """One forward-Euler step, NumPy."""
    return np.asarray(x, dtype=float) + ts * continuous_np(x, u, m)


def rollout_np(x0: np.ndarray, inputs: np.ndarray, m: ModelSpec, ts: float) -> np.ndarray:
    """Predicted states (N+1, Na, 8) from x0 (Na, 8) and inputs (N, Na, 3)."""
    xs = [np.asarray(x0, dtype=float)]
    for u in np.asarray(inputs, dtype=float):
        xs.append(euler_np(xs[-1], u, m, ts))
    return np.stack(xs)
