"""Adaptive separation margins (codegen.symbolic.margins): the recovery curve, the coast and
the scales (s0, cap), checked against plain NumPy and against the geometry they describe."""

import numpy as np
import pytest

from codegen.spec.loader import load_problem
from codegen.symbolic.dynamics import euler_np
from codegen.symbolic.kernels import build_kernels, pair_g
from codegen.symbolic.margins import best_effort_reach, coast_steps, recovery_curve

SHIPPED = "problems/formation.yaml"
SHARE_KEY = "separation.target_share"
TARGET_SHARE = 0.75


@pytest.fixture(scope="module")
def spec():
    return load_problem(
        SHIPPED,
        ["agents=2", "separation.soft_weight=null", "separation.recovery=0.5", f"{SHARE_KEY}=0.75"],
    )


@pytest.fixture(scope="module")
def kernels(spec):
    return build_kernels(spec)


def test_best_effort_reach_is_two_agents_tilting_apart_at_the_rate_limit(spec):
    """Independent NumPy rollout: roll references ramped apart by rate_max per step."""
    h, v = best_effort_reach(spec)
    m, ts = spec.model, spec.horizon.ts
    x = np.zeros((2, 8))
    phi = np.zeros(2)
    reach = [0.0]
    for _ in range(spec.horizon.N):
        phi = np.clip(phi + np.array([-0.07, 0.07]), -0.4, 0.4)
        x = np.array([euler_np(x[i], [m.g, phi[i], 0.0], m, ts) for i in range(2)])
        reach.append(abs(x[1, 1] - x[0, 1]))
    np.testing.assert_allclose(h, reach, rtol=1e-12, atol=1e-15)
    # Forward Euler: the first two states cannot move; a few millimetres by j = 5.
    assert h[0] == h[1] == h[2] == 0 and 1e-3 < h[5] < 1e-2
    assert v[1] == 0 and v[2] > 0.01  # thrust acts on the position one state earlier


def test_recovery_curve_is_monotone_from_0_to_1_and_all_ones_when_fixed(spec):
    rho = np.array(recovery_curve(spec))
    h, _ = best_effort_reach(spec)
    assert rho.shape == (spec.horizon.N + 1,)
    assert rho[0] == 0 and rho[-1] == 1 and np.all(np.diff(rho) >= 0)
    # Before it saturates, rho is recovery x the horizontal reach in units of the margin
    # (the vertical reach, thrust against thrust, is larger and does not bind).
    j = int(np.argmax(rho >= 1)) - 1
    assert rho[j] == pytest.approx(0.5 * h[j] / 0.1, rel=1e-12)
    assert coast_steps(spec) == int(np.sum(rho[1:] <= 0.05))
    fixed = load_problem(SHIPPED, ["agents=2", "separation.recovery=null"])
    assert recovery_curve(fixed) == (1.0,) * (spec.horizon.N + 1) and coast_steps(fixed) == 0


def _scale(kernels, x0, up, tgt):
    coast = [np.array(kernels.coast(x0[i], up[i], np.zeros(3))).ravel() for i in range(2)]
    return np.array(kernels.pair_scale(coast[0], coast[1], tgt[0], tgt[1])).ravel()


def test_pair_scale_at_rest_is_the_cylinder_the_pair_lies_on(kernels, spec):
    """Agents at rest at hover: the coast stays put, so s0 is the scale of their distance:
    r_safety + s0 margin = distance; cap is TARGET_SHARE x the set-points' scale."""
    up = np.tile([spec.model.g, 0, 0], (2, 1))
    for d, t, s0, cap in [
        (0.45, 0.5, 0.5, TARGET_SHARE),  # inside the planning cylinder, set-points on it
        (1.00, 2.0, 1.0, 1.0),  # far apart
        (0.30, 0.55, 0.0, min(1.0, TARGET_SHARE * 1.5)),  # inside the true cylinder
        (0.47, 0.40, 0.7, 0.0),  # set-points on the true boundary: no margin
    ]:
        x0 = np.zeros((2, 8))
        x0[:, 2] = 1.0
        x0[1, 1] = d
        tgt = np.array([[5, 0, 1], [5, t, 1]], float)
        np.testing.assert_allclose(_scale(kernels, x0, up, tgt), [s0, cap], atol=1e-12)


def test_pair_scale_vertical_side_and_the_coast(kernels, spec):
    up = np.tile([spec.model.g, 0, 0], (2, 1))
    x0 = np.zeros((2, 8))
    x0[:, 2] = [1.0, 2.05]  # stacked, |dz| = L + 0.05: half the vertical margin
    tgt = np.array([[0, 0, 1], [0, 0, 3]], float)
    np.testing.assert_allclose(_scale(kernels, x0, up, tgt), [0.5, 1.0], atol=1e-9)
    # Closing at 0.2 m/s each along y from 0.5 m: the coast (J0 steps) brings them to
    # 0.5 - 0.4 J0 ts, and s0 is the scale there, not the scale now (which is 1).
    x0 = np.zeros((2, 8))
    x0[:, 2] = 1.0
    x0[1, 1] = 0.5
    x0[:, 4] = [0.2, -0.2]
    tgt = np.array([[5, 0, 1], [5, 1, 1]], float)
    j0 = coast_steps(spec)
    d = [0.5 - 0.4 * spec.horizon.ts * j for j in range(j0 + 1)]
    s0 = _scale(kernels, x0, up, tgt)[0]
    # Drag slows the coast a little: s0 lies between the constant-velocity value and 1.
    assert (min(d) - 0.4) / 0.1 - 1e-9 <= s0 < 1.0


def test_pair_term_uses_the_stage_scale(kernels, spec):
    """g of the pair kernel equals pair_g at s = min(cap, min(1, s0 + rho))."""
    pi, pl = np.array([0, 0, 1.0]), np.array([0.3, 0.2, 1.2])
    for s0, cap, rho in [(0.2, 0.9, 0.1), (0.2, 0.25, 0.5), (0.9, 1.0, 0.5), (0.0, 0.0, 1.0)]:
        g = float(kernels.pair(pi, pl, [s0, cap, rho], 0, 1)[0])
        s = min(cap, min(1.0, s0 + rho))
        assert g == pytest.approx(float(pair_g(pi, pl, spec, s)), rel=1e-14)
    # The planning radius at that scale, by hand (normalized scaling).
    s = 0.3
    rs, big_l = 0.4 + s * 0.1, 1.0 + s * 0.1
    dz = 0.2
    h = (big_l - dz) * (big_l + dz) * (rs**2 - 0.3**2 - 0.2**2) / (big_l**2 * 2 * rs)
    assert float(kernels.pair(pi, pl, [0.3, 1.0, 0.0], 0, 1)[0]) == pytest.approx(h, rel=1e-12)
