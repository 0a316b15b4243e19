"""The layouts of docs/model.md (the wire contract) and their use in manifest and crate."""

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import PROBLEMS

from codegen.backend.c_code import generate_c
from codegen.backend.render import render_tree, view_model
from codegen.spec.layout import ND, NO, NU, NX, Layout
from codegen.spec.loader import load_problem
from codegen.symbolic.kernels import build_kernels


def test_sizes_follow_the_model_doc():
    """docs/model.md#layouts-the-wire-contract: z, p and F sizes, p's blocks in order (the
    disturbance block, 3 Na, after the obstacles) and the pair order."""
    lay = Layout(agents=4, horizon=30, capacity=2)
    assert lay.n_z == 3 * 30 * 4
    assert lay.n_p == 4 * 8 + 4 * 3 + 4 * 8 + 2 * 5 + 4 * 3 + 2 * 2 + 4
    assert lay.n_f == 30 * 4 * 2 + 30 * 6 + 4 * 30 * 4
    assert [b.name for b in lay.p_blocks] == [
        "x0",
        "u_prev",
        "x_ref",
        "obstacles",
        "disturbance",
        "obstacle_velocity",
        "inactive",
    ]
    assert [b.offset for b in lay.p_blocks] == [0, 32, 44, 76, 86, 98, 102]
    # A trajectory build appends the window of (N + 1) Na reference states.
    traj = Layout(agents=4, horizon=30, capacity=2, trajectory=True)
    assert traj.p_blocks[:-1] == lay.p_blocks
    assert traj.p_blocks[-1].name == "reference_trajectory"
    assert traj.p_blocks[-1].offset == lay.n_p and traj.n_p == lay.n_p + 31 * 4 * 8
    assert lay.pairs()[:3] == [(0, 1), (0, 2), (0, 3)]


def test_z_is_time_major():
    lay = Layout(agents=3, horizon=5, capacity=0)
    assert lay.z_index(0, 0, 0) == 0
    assert lay.z_index(0, 2, 1) == 7
    assert lay.z_index(1, 0, 0) == 9
    z = np.arange(lay.n_z, dtype=float)
    assert lay.z_to_inputs(z)[1, 0, 0] == 9
    np.testing.assert_array_equal(lay.inputs_to_z(lay.z_to_inputs(z)), z)


def test_pack_unpack_roundtrip_and_errors():
    lay = Layout(agents=2, horizon=4, capacity=3)
    rng = np.random.default_rng(1)
    x0, up, xr = rng.normal(size=(2, NX)), rng.normal(size=(2, NU)), rng.normal(size=(2, NX))
    obs = [[3, 0, 1, 0.8, 10]]
    assert np.all(lay.unpack_p(lay.pack_p(x0, up, xr, obs))["disturbance"] == 0)  # default
    d = rng.normal(size=(2, 3))
    p = lay.pack_p(x0, up, xr, obs, d)
    back = lay.unpack_p(p)
    np.testing.assert_array_equal(back["x0"], x0)
    np.testing.assert_array_equal(back["disturbance"], d)
    np.testing.assert_array_equal(back["obstacles"][0], obs[0])
    assert np.all(back["obstacles"][1:] == 0)  # unused slots are inactive (r = 0)
    with pytest.raises(ValueError, match="x0"):
        lay.pack_p(x0[:1], up, xr)
    with pytest.raises(ValueError, match="capacity"):
        lay.pack_p(x0, up, xr, np.zeros((4, NO)))
    with pytest.raises(ValueError, match="obstacles"):
        lay.pack_p(x0, up, xr, np.zeros((1, 4)))
    with pytest.raises(ValueError, match="disturbance"):
        lay.pack_p(x0, up, xr, obs, np.zeros((2, 2)))


def rendered_sizes(crate: Path) -> tuple[dict[str, int], dict[str, int], int]:
    """NX, NU, NO, ND as dims.rs and the C header state them, and U_MIN's length in dims.rs."""
    dims = (crate / "src" / "dims.rs").read_text()
    header = (crate / "include" / "problem.h").read_text()
    names = ("NX", "NU", "NO", "ND")
    rust = {n: int(re.search(rf"^pub const {n}: usize = (\d+);$", dims, re.M)[1]) for n in names}
    c = {n: int(re.search(rf"^#define CNMPC_{n} (\d+) ", header, re.M)[1]) for n in names}
    u_min = int(re.search(r"^pub const U_MIN: \[f64; (\d+)\]", dims, re.M)[1])
    return rust, c, u_min


def test_rendered_sizes_are_the_layouts(tmp_path):
    """The crate's per-agent and per-obstacle sizes come from layout.py through the view model:
    the rendered dims.rs and header state layout.py's, and follow the view when it changes."""
    spec = load_problem(PROBLEMS / "formation.yaml", ["agents=2"])
    view = view_model(spec, generate_c(build_kernels(spec), "cnmpc_x"), "0" * 64)
    render_tree("crate", tmp_path / "shipped", view)
    ours = {"NX": NX, "NU": NU, "NO": NO, "ND": ND}
    assert rendered_sizes(tmp_path / "shipped") == (ours, ours, NU)
    other = {"NX": 9, "NU": 4, "NO": 6, "ND": 2}
    render_tree("crate", tmp_path / "other", {**view, **{k.lower(): v for k, v in other.items()}})
    assert rendered_sizes(tmp_path / "other") == (other, other, 4)


def test_pack_the_changing_world_blocks():
    """Velocities (as a block or as 7-value rows), inactive flags and the window land in their
    blocks; zeros by default; bad values and shapes are refused naming the argument."""
    lay = Layout(agents=2, horizon=3, capacity=2, trajectory=True)
    x0, up, xr = np.ones((2, NX)), np.ones((2, NU)), np.ones((2, NX))
    plain = lay.unpack_p(lay.pack_p(x0, up, xr, [[1, 2, 1, 0.5, 4]]))
    assert np.all(plain["obstacle_velocity"] == 0) and np.all(plain["inactive"] == 0)
    assert np.all(plain["reference_trajectory"] == 0)
    rows7 = lay.unpack_p(lay.pack_p(x0, up, xr, [[1, 2, 1, 0.5, 4, -1.0, 0.5]]))
    np.testing.assert_array_equal(rows7["obstacles"][0], [1, 2, 1, 0.5, 4])
    np.testing.assert_array_equal(rows7["obstacle_velocity"], [[-1.0, 0.5], [0.0, 0.0]])
    window = np.arange(4 * 2 * NX, dtype=float).reshape(4, 2, NX)
    named = lay.unpack_p(
        lay.pack_p(
            x0,
            up,
            xr,
            [[1, 2, 1, 0.5, 4]],
            obstacle_velocity=[[-1.0, 0.5]],
            inactive=[0, 1],
            reference_trajectory=window,
        )
    )
    np.testing.assert_array_equal(named["obstacle_velocity"], rows7["obstacle_velocity"])
    np.testing.assert_array_equal(named["inactive"], [0, 1])
    np.testing.assert_array_equal(named["reference_trajectory"], window)
    with pytest.raises(ValueError, match="inactive"):
        lay.pack_p(x0, up, xr, inactive=[0, 2])
    with pytest.raises(ValueError, match="reference_trajectory"):
        lay.pack_p(x0, up, xr, reference_trajectory=window[:-1])
    with pytest.raises(ValueError, match="given twice"):
        lay.pack_p(x0, up, xr, [[1, 2, 1, 0.5, 4, 1, 1]], obstacle_velocity=[[1, 1]])
    with pytest.raises(ValueError, match="no reference_trajectory"):
        Layout(2, 3, 2).pack_p(x0, up, xr, reference_trajectory=window)
