"""The crate's loops over the C kernels evaluate exactly the OCP that CasADi assembles."""

import subprocess

import numpy as np
import pytest

from codegen.backend.manifest import binary_path
from codegen.spec.layout import Layout
from codegen.symbolic.kernels import build_kernels
from codegen.symbolic.ocp import build_ocp
from codegen.verify import metrics

#: Adaptive margins on (the shipped margins with separation.recovery, opt-in).
ADAPTIVE = (
    "separation.margin=0.1",
    "separation.vertical_margin=0.1",
    "separation.soft_weight=null",
    "separation.recovery=0.5",
)


#: Soft margins (opt-in): the pair kernel adds their Huber cost.
SOFT = (
    "separation.margin=0.1",
    "separation.vertical_margin=0.1",
    "separation.soft_weight=10000",
)


def pair_scales(spec, p):
    """(s0, cap) of every pair at parameter p, from the kernels (NPAIRS x 2)."""
    k = build_kernels(spec)
    lay = Layout.from_spec(spec)
    blk = lay.unpack_p(p)
    x0, up, dist, xr = blk["x0"], blk["u_prev"], blk["disturbance"], blk["x_ref"]
    coast = [k.coast(x0[i], up[i], dist[i]) for i in range(lay.agents)]
    rows = [k.pair_scale(coast[i], coast[q], xr[i][:3], xr[q][:3]) for i, q in lay.pairs()]
    return np.array([np.array(r).ravel() for r in rows])


def crate_eval(res, p, z, c):
    """(psi, psi value-only, cost, grad, F) from the crate's `solve-stdin --eval`."""
    exe = binary_path(res.crate_dir, res.manifest, "solve-stdin")
    line = " ".join(repr(float(v)) for v in [*p, *z, c]) + "\n"
    out = subprocess.run(
        [str(exe), "--eval"], input=line, capture_output=True, text=True, check=True
    ).stdout.split()
    assert out[0] == "EVAL", out[:3]
    v = np.array([float(t) for t in out[1:]])
    n_z = len(z)
    return v[0], v[1], v[2], v[3 : 3 + n_z], v[3 + n_z :]


def states(na, rng, spacing=0.2, ref_spacing=0.0):
    """Parameters where obstacle, pair and rate terms are all nonzero (agents close, inside
    the cylinder's reach), plus an inactive obstacle slot. `spacing` / `ref_spacing`: of the
    agents and of their set-points along y."""
    lay = Layout(na, 30, 2)
    x0 = np.zeros((na, 8))
    x0[:, 0] = 2.1 + rng.normal(0, 0.05, na)
    x0[:, 1] = spacing * (np.arange(na) - (na - 1) / 2)
    x0[:, 2] = 1.0 + rng.normal(0, 0.1, na)
    x0[:, 3] = 1.0
    xr = np.zeros((na, 8))
    xr[:, :3] = [6.0, 0.0, 1.0]
    xr[:, 1] = ref_spacing * (np.arange(na) - (na - 1) / 2)
    up = np.tile([9.82, 0.1, -0.1], (na, 1))
    return lay.pack_p(x0, up, xr, [[3, 0, 1, 0.8, 10]])


@pytest.mark.parametrize(
    "na,overrides",
    [
        (2, ()),
        (4, ()),
        (4, ("solver.scaling=normalized", "separation.margin=0.05", "obstacles.margin=0.1")),
        # Adaptive margins with pairs inside the planning cylinder and set-points inside the
        # margins: every pair has its own scale (s0, cap) and every state its own rho_j.
        (4, ADAPTIVE),
        # Soft margins: pairs deep inside (the linear part), in the band and near its corner.
        (4, SOFT),
    ],
)
def test_psi_gradient_and_f_match_casadi(crates, na, overrides):
    spec, res = crates("formation.yaml", (f"agents={na}", "obstacles.capacity=2", *overrides))
    fns = build_ocp(spec).functions()
    rng = np.random.default_rng(na)
    lay = Layout(na, 30, 2)
    adaptive = overrides == ADAPTIVE
    for trial in range(3):
        p = states(na, rng, 0.44, 0.46) if adaptive else states(na, rng)
        if adaptive:
            scales = pair_scales(spec, p)
            assert np.any((scales[:, 0] > 0.05) & (scales[:, 0] < 0.95)), scales
            assert np.any((scales[:, 1] > 0.05) & (scales[:, 1] < 0.95)), scales
        z = np.tile([9.82, 0.0, 0.0], lay.n_z // 3) + rng.normal(0, 0.15, lay.n_z)
        if overrides == SOFT:
            pos = metrics.predicted_states(spec, p, z)[1:, :, :3]
            assert metrics.soft_margin_cost(spec, pos) > 0
        c = [1.0, 100.0, 1e4][trial]
        psi, psi_only, cost, grad, f = crate_eval(res, p, z, c)
        psi_c, grad_c = fns["psi_grad"](z, p, c)
        f_c = np.array(fns["f"](z, p)).ravel()
        assert np.count_nonzero(f_c[: lay.n_f_obstacle]) > 0
        assert np.count_nonzero(f_c[lay.f_blocks[1].offset : lay.f_blocks[2].offset]) > 0
        assert np.count_nonzero(f_c[lay.f_blocks[2].offset :]) > 0
        assert psi == pytest.approx(float(psi_c), rel=1e-12)
        assert psi_only == pytest.approx(psi, rel=1e-14)
        assert cost == pytest.approx(float(fns["cost"](z, p)), rel=1e-12)
        np.testing.assert_allclose(f, f_c, rtol=1e-12, atol=1e-14)
        grad_c = np.array(grad_c).ravel()
        np.testing.assert_allclose(grad, grad_c, rtol=1e-9, atol=1e-9 * np.abs(grad_c).max())
