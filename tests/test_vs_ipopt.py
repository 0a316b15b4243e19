"""The crate against IPOPT (CasADi nlpsol) on the same OCP with exact inequality constraints
(finite cylinders and the separation half-height, codegen.verify.ipopt).

Costs and violations are recomputed in NumPy from the returned inputs
(codegen.verify.metrics), never taken from either solver's report. The states are chosen so
that, at IPOPT's optimum, obstacle, separation and rate constraints are active.
"""

import numpy as np
import pytest

from codegen.runtime import cold_guess, open_solver
from codegen.spec.layout import Layout
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference


def formation_states(na):
    """Agents 0.8 m before the cylinder at x = 3, flying at vx towards x = 6."""
    out = []
    for shift, vx, spacing in ((0.15, 1.0, 0.5), (-0.3, 1.5, 0.45), (0.0, 0.5, 0.42)):
        x0 = np.zeros((na, 8))
        x0[:, 0], x0[:, 2], x0[:, 3] = 1.2, 1.0, vx
        x0[:, 1] = spacing * (np.arange(na) - (na - 1) / 2) + shift
        xr = np.zeros((na, 8))
        xr[:, 0], xr[:, 1], xr[:, 2] = 6.0, x0[::-1, 1], 1.0
        out.append((x0, xr, [[3, 0, 1, 0.8, 10]]))
    # Head-on: agents 0 and 1 swap places nearly on one line, away from the obstacle.
    x0 = np.zeros((na, 8))
    xr = np.zeros((na, 8))
    for i in range(na):
        side = 1 if i % 2 == 0 else -1
        x0[i, :4] = [-1.0 * side, 0.05 * side + 1.2 * (i // 2), 1.0, 0.8 * side]
        xr[i, :3] = [2.0 * side, 0.05 * side + 1.2 * (i // 2), 1.0]
    out.append((x0, xr, [[3, 6, 1, 0.8, 10]]))
    return out


def activity(spec, p, z):
    """Slack of the closest obstacle, pair and rate constraint at a solution (<= 0: active)."""
    lay = Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)
    blocks = lay.unpack_p(p)
    pos = metrics.predicted_states(spec, p, z)[1:, :, :3]
    ox, oy, _, r, _ = blocks["obstacles"][0]
    obs = np.min(np.hypot(pos[..., 0] - ox, pos[..., 1] - oy)) - r
    sep = min(np.min(np.hypot(*(pos[:, i, :2] - pos[:, k, :2]).T)) for i, k in lay.pairs())
    u = lay.z_to_inputs(z)
    prev = np.concatenate([blocks["u_prev"][None], u[:-1]])
    rate = spec.inputs.rate_max[0] - np.max(np.abs(u[..., 1:] - prev[..., 1:]))
    return obs, sep - spec.separation.r_safety, rate


@pytest.mark.parametrize("na", [2, 4])
def test_matches_ipopt_cost_and_constraints(crates, accurate, na):
    spec, res = crates("formation.yaml", (f"agents={na}", *accurate))
    lay = Layout(na, spec.horizon.N, spec.obstacles.capacity)
    ref = IpoptReference(spec)
    active = np.zeros(3, dtype=bool)
    up = np.tile(spec.u_ref, (na, 1))
    with open_solver("stdin", res.crate_dir) as solver:
        for x0, xr, obs in formation_states(na):
            p = lay.pack_p(x0, up, xr, obs)
            ours = solver.solve_raw(p, cold_start=True)
            z_ours = np.asarray(ours.solution, dtype=float)
            theirs = ref.solve(p, cold_guess(res.manifest))
            assert theirs.success, theirs.status
            assert ours.exit_status == "Converged"
            assert theirs.max_slack < 1e-6, theirs  # feasible: the exact penalty is idle
            c_ours, c_ipopt = metrics.cost(spec, p, z_ours), metrics.cost(spec, p, theirs.z)
            assert abs(c_ours - c_ipopt) <= 0.01 * c_ipopt, (c_ours, c_ipopt)
            v = metrics.violations(spec, p, z_ours)
            assert v.obstacle < 1e-3 and v.separation < 1e-3, v
            assert v.rate < 1e-3 and v.bounds == 0.0, v
            active |= np.array(activity(spec, p, theirs.z)) < 1e-6
    assert active.all(), f"not every constraint family was active at IPOPT's optimum: {active}"
