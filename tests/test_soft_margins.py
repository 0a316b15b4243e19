"""Soft separation margins (separation.soft_weight): the hard cylinder keeps hard_share of the
margins, the band out to the planning cylinder is a smoothed exact penalty in the cost."""

import numpy as np
import pytest

from codegen.errors import ProblemFileError
from codegen.runtime import cold_guess, open_solver
from codegen.spec.layout import Layout
from codegen.spec.loader import load_problem
from codegen.symbolic.kernels import build_kernels
from codegen.symbolic.ocp import build_ocp
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference
from tests.conftest import PROBLEMS

#: Soft margins on the formation (0.1 m radial and vertical margins, hard share 0.4).
SOFT = (
    "separation.margin=0.1",
    "separation.vertical_margin=0.1",
    "separation.soft_weight=10000",
    "separation.hard_share=0.4",
    "separation.soft_smoothing=0.01",
)
HARD = (*(o for o in SOFT if "soft" not in o), "separation.soft_weight=null")


def _spec(*overrides):
    return load_problem(PROBLEMS / "formation.yaml", ["agents=2", *overrides])


def _huber(d, eps):
    d = max(d, 0.0)
    return d * d / (2 * eps) if d < eps else d - eps / 2


def _depth(rho, dz, rs, big_l):
    """Normalized depth inside the cylinder (rs, L): the pair term's g / (L^2 2 rs)."""
    return max(big_l - dz, 0) * max(big_l + dz, 0) * (rs**2 - rho**2) / (big_l**2 * 2 * rs)


def _pair(spec, rho, dz=0.0, y=0.0, c=1.0):
    k = build_kernels(spec)
    g, phi, g_i, _ = k.pair([0, 0, 1], [rho, 0, 1 + dz], [1, 1, 1], y, c)
    return float(g), float(phi), np.array(g_i).ravel()


def test_soft_and_adaptive_margins_are_exclusive():
    with pytest.raises(ProblemFileError, match="separation.recovery"):
        _spec(*SOFT, "separation.recovery=0.5")


def test_hard_share_out_of_range_is_named():
    with pytest.raises(ProblemFileError, match="separation.hard_share"):
        _spec(*SOFT, "separation.hard_share=1.5")


@pytest.mark.parametrize("rho", [0.47, 0.45, 0.498])
def test_pair_kernel_prices_the_band_and_keeps_the_hard_share(rho):
    """In the band (hard radius 0.44 < rho < 0.5) the constraint holds and the share is the
    Huber cost; without soft margins the same state violates the hard margin."""
    soft = _spec(*SOFT)
    g, phi, _ = _pair(soft, rho)
    assert g < 0  # outside the hard cylinder r_safety + 0.4 * margin = 0.44
    want = 1e4 * _huber(_depth(rho, 0.0, 0.5, 1.1), 0.01)
    assert want > 0 and phi == pytest.approx(want, rel=1e-12)
    g_hard, phi_hard, _ = _pair(_spec(*HARD), rho, c=1e3)
    assert g_hard > 0 and phi_hard == pytest.approx(1e3 * g_hard**2, rel=1e-12)


def test_soft_cost_is_an_exact_penalty_with_bounded_slope():
    """Beyond the smoothing depth the cost is linear with slope soft_weight per metre of
    (normalized) depth: a state the noise put deep inside costs a bounded push."""
    spec = _spec(*SOFT, "separation.hard_share=0")
    rhos = (0.45, 0.43, 0.41)
    phis = [_pair(spec, r)[1] for r in rhos]
    depths = [_depth(r, 0.0, 0.5, 1.1) for r in rhos]
    assert min(depths) > 0.01
    slopes = np.diff(phis) / np.diff(depths)
    np.testing.assert_allclose(slopes, 1e4, rtol=1e-10)
    assert _pair(spec, 0.52)[1] == 0.0 and _pair(spec, 0.45, dz=1.2)[1] == 0.0


def test_inside_the_hard_cylinder_both_terms_add():
    spec = _spec(*SOFT)
    g, phi, _ = _pair(spec, 0.42, c=100.0)
    assert g > 0
    soft = 1e4 * _huber(_depth(0.42, 0.0, 0.5, 1.1), 0.01)
    assert phi == pytest.approx(100.0 * g**2 + soft, rel=1e-12)


def test_vertical_band_is_soft_too():
    """A pair one above the other with |dz| between L + 0.4 vm and L + vm is in the band."""
    spec = _spec(*SOFT)
    g, phi, _ = _pair(spec, 0.1, dz=1.07)
    assert g <= 0 and phi == pytest.approx(
        1e4 * _huber(_depth(0.1, 1.07, 0.5, 1.1), 0.01), rel=1e-12
    )


def test_zero_margins_leave_no_band():
    spec = _spec(*SOFT, "separation.margin=0", "separation.vertical_margin=0")
    assert not spec.separation.soft
    g, phi, _ = _pair(spec, 0.45)
    assert g < 0 and phi == 0.0


def test_ocp_cost_matches_numpy_with_soft_margins():
    """CasADi's l(z, p) includes the soft margins' cost exactly as metrics.cost does."""
    spec = load_problem(PROBLEMS / "formation.yaml", ["agents=3", *SOFT])
    fns = build_ocp(spec).functions()
    lay = Layout.from_spec(spec)
    rng = np.random.default_rng(4)
    x0 = np.zeros((3, 8))
    x0[:, 1] = [-0.46, 0.0, 0.47]
    x0[:, 2] = [1.0, 1.02, 0.98]
    xr = x0.copy()
    p = lay.pack_p(x0, np.tile([9.82, 0, 0], (3, 1)), xr, [[3, 0, 1, 0.8, 10]])
    for _ in range(3):
        z = np.tile([9.82, 0.0, 0.0], lay.n_z // 3) + rng.normal(0, 0.05, lay.n_z)
        pos = metrics.predicted_states(spec, p, z)[1:, :, :3]
        assert metrics.soft_margin_cost(spec, pos) > 0
        assert float(fns["cost"](z, p)) == pytest.approx(metrics.cost(spec, p, z), rel=1e-11)


def test_crate_matches_ipopt_with_soft_margins(crates, accurate):
    """Agents 0.46 m apart with set-points on the planning radius, and the reverse: IPOPT's
    optimum (the same soft cost, true inequality constraints on the hard cylinder) is a
    solution of the crate's problem too (from it, the crate stays there), and the crate's
    reported cost is the OCP's, soft part included. Cold, the crate may pick another escape of
    the three agents (a zig-zag or a spread: the OCP is not convex), close in cost."""
    na = 3
    spec, res = crates("formation.yaml", (f"agents={na}", *accurate, *SOFT))
    lay = Layout.from_spec(spec)
    ref = IpoptReference(spec)
    assert ref.soft and ref.r_safety == pytest.approx(0.44)
    up = np.tile(spec.u_ref, (na, 1))
    with open_solver("stdin", res.crate_dir) as solver:
        for spacing, ref_spacing in ((0.46, 0.5), (0.5, 0.47)):
            x0 = np.zeros((na, 8))
            x0[:, 1] = spacing * (np.arange(na) - 1)
            x0[:, 2] = 1.0
            xr = np.zeros((na, 8))
            xr[:, 1] = ref_spacing * (np.arange(na) - 1)
            xr[:, 2] = 1.0
            p = lay.pack_p(x0, up, xr, [[3, 5, 1, 0.8, 10]])
            theirs = ref.solve(p, cold_guess(res.manifest))
            assert theirs.success and theirs.max_slack < 1e-6, theirs
            c_ipopt = metrics.cost(spec, p, theirs.z)
            cold = solver.solve_raw(p, cold_start=True)
            warm = solver.solve_raw(p, initial_guess=theirs.z.tolist())
            for ours in (cold, warm):
                assert ours.exit_status == "Converged", ours.exit_status
                z = np.asarray(ours.solution, float)
                pos = metrics.predicted_states(spec, p, z)[1:, :, :3]
                assert metrics.soft_margin_cost(spec, pos) > 0  # the band is priced
                c_ours = metrics.cost(spec, p, z)
                assert ours.cost == pytest.approx(c_ours, rel=1e-9)
                assert c_ours >= c_ipopt * (1 - 1e-4), (c_ours, c_ipopt)
                # the hard cylinder (r_safety + 0.04 m, L + 0.04 m) holds
                assert metrics.separation_shortfall(pos, 0.44, 1.04) < 2e-4
            assert metrics.cost(spec, p, np.asarray(warm.solution)) == pytest.approx(
                c_ipopt, rel=1e-3
            )
            assert metrics.cost(spec, p, np.asarray(cold.solution)) <= 1.02 * c_ipopt


def test_ipopt_reference_plans_with_the_problems_own_margins():
    """The IPOPT reference with the problem's own margins uses the vertical margin too (it used
    the radial one alone) and, with soft margins, the hard share and the price; explicit
    margins (the baseline's 0) are the nominal cylinder without a price."""
    hard = load_problem(PROBLEMS / "formation.yaml", ["agents=2", *HARD])
    own = IpoptReference(hard)
    assert own.r_safety == pytest.approx(0.5) and own.half_height == pytest.approx(1.1)
    assert not own.soft
    nominal = IpoptReference(hard, separation_margin=0.0)
    assert nominal.r_safety == 0.4 and nominal.half_height == 1.0
    soft = IpoptReference(load_problem(PROBLEMS / "formation.yaml", ["agents=2", *SOFT]))
    assert soft.soft and soft.r_safety == pytest.approx(0.44)
    assert soft.half_height == pytest.approx(1.04)
    # a pair 0.1 m apart horizontally and 1.05 m vertically: inside L + 0.1, outside L
    lay = Layout.from_spec(hard)
    x0 = np.zeros((2, 8))
    x0[:, 2] = [1.0, 2.05]
    p = lay.pack_p(x0, np.tile(hard.u_ref, (2, 1)), x0, None)
    z = np.tile(hard.u_ref, lay.n_z // 3)
    a_own = own.term_values_np(p, z)[-1]
    a_nom = nominal.term_values_np(p, z)[-1]
    assert a_own.min() > 0 and a_nom.min() < 0  # the term is active only with the margins


#: A state of the noise-free formation (Na 4, soft margins): agents hovering 0.15 m above
#: their set-points, pairs on the planning radius (docs/solver.md, "A stationarity test").
_STUCK_X = [
    [5.993, -0.757, 1.163, 0.008, -0.004, 0.042, 0.0002, 0.0002],
    [5.929, -0.261, 1.145, -0.001, -0.006, 0.038, 0.0003, -0.0001],
    [5.929, 0.261, 1.145, -0.001, 0.006, 0.038, -0.0003, -0.0001],
    [5.993, 0.757, 1.163, 0.008, 0.004, 0.042, -0.0002, 0.0002],
]


@pytest.mark.crate
def test_stationarity_tolerance_reaches_the_optimum_where_the_residual_test_stops(crates):
    """Cold from this state OpEn's test stops at once (a tiny step size in the soft price's
    corner): cost 1.4x IPOPT's. solver.stationarity_tolerance: 1 runs on to IPOPT's cost."""
    base = ("agents=4", "solver.max_time_ms=null", *SOFT)
    x0 = np.array(_STUCK_X)
    xr = np.zeros((4, 8))
    xr[:, 0], xr[:, 1], xr[:, 2] = 6.0, [-0.75, -0.25, 0.25, 0.75], 1.0
    costs = {}
    for extra in ("solver.stationarity_tolerance=null", "solver.stationarity_tolerance=1"):
        spec, res = crates("formation.yaml", (*base, extra))
        lay = Layout.from_spec(spec)
        p = lay.pack_p(x0, np.tile(spec.u_ref, (4, 1)), xr, [[3, 0, 1, 0.8, 10]])
        with open_solver("inproc", res.crate_dir) as solver:
            ours = solver.solve_raw(p, cold_start=True)
        assert ours.exit_status == "Converged", ours.exit_status
        costs[extra] = metrics.cost(spec, p, np.asarray(ours.solution, float))
    theirs = IpoptReference(spec).solve(p, cold_guess(res.manifest))
    assert theirs.success and theirs.max_slack < 1e-6, theirs
    c_ipopt = metrics.cost(spec, p, theirs.z)
    assert costs["solver.stationarity_tolerance=null"] > 1.2 * c_ipopt, (costs, c_ipopt)
    assert costs["solver.stationarity_tolerance=1"] <= 1.01 * c_ipopt, (costs, c_ipopt)
