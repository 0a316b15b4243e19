"""Building: cache, --force, atomic replacement, portable crate, deterministic rendering."""

import json
import os
import shutil
import subprocess
import time

import casadi as ca
import numpy as np
import pytest
from conftest import PROBLEMS

from codegen.backend.build import BuildError, build, problem_hash
from codegen.backend.c_code import generate_c
from codegen.backend.manifest import Manifest
from codegen.backend.render import render_crate
from codegen.spec.loader import load_problem
from codegen.symbolic.kernels import build_kernels


def spec2(*extra):
    return load_problem(PROBLEMS / "formation.yaml", ["agents=2", *extra])


def test_manifest_has_what_tools_read(crates):
    spec, res = crates("formation.yaml", ("agents=2",))
    m = json.loads((res.crate_dir / "manifest.json").read_text())
    for key in (
        "name",
        "agents",
        "horizon",
        "ts",
        "n_z",
        "n_p",
        "obstacle_capacity",
        "n_f",
        "layout",
        "solver",
        "server",
        "problem_hash",
        "versions",
    ):
        assert key in m, key
    n_p = 2 * 8 + 2 * 3 + 2 * 8 + 5 + 2 * 3 + 2 + 2  # ... | obstacle_velocity | inactive
    assert (m["agents"], m["horizon"], m["n_z"], m["n_p"]) == (2, 30, 180, n_p)
    assert m["n_f"] == 30 * 2 * 1 + 30 * 1 + 4 * 30 * 2
    assert [b["name"] for b in m["layout"]["p"]] == [
        "x0",
        "u_prev",
        "x_ref",
        "obstacles",
        "disturbance",
        "obstacle_velocity",
        "inactive",
    ]
    assert m["layout"]["reference"] == "setpoint"
    assert m["server"]["ip"] == "127.0.0.1" and m["server"]["port"] == 8333
    assert (res.crate_dir / m["server"]["binary"]).is_file()
    assert set(m["versions"]) == {"cnmpc-gen", "casadi", "rustc"}
    dims = (res.crate_dir / "src" / "dims.rs").read_text()
    assert f"pub const NZ: usize = {m['n_z']};" in dims
    assert f"pub const NF: usize = {m['n_f']};" in dims


@pytest.mark.crate
def test_cached_rebuild_is_fast_and_force_rebuilds(tmp_path):
    spec = spec2()
    first = build(spec, tmp_path / "c")
    assert not first.cached
    t0 = time.perf_counter()
    again = build(spec, tmp_path / "c")
    assert again.cached and time.perf_counter() - t0 < 1.0
    forced = build(spec, tmp_path / "c", force=True)
    assert not forced.cached
    # The scenario does not change the crate, a solver setting does.
    assert problem_hash(spec2("scenario.seed=7")) == problem_hash(spec)
    assert problem_hash(spec2("solver.max_outer_iterations=5")) != problem_hash(spec)


@pytest.mark.crate
def test_failed_build_leaves_previous_crate_intact(tmp_path, monkeypatch):
    spec = spec2()
    good = build(spec, tmp_path / "c")
    before = Manifest.load(good.crate_dir).data
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(BuildError) as err:
        build(spec2("solver.max_outer_iterations=7"), tmp_path / "c")
    assert "could not run the C compiler" in err.value.details
    assert "TARGET_CC" in err.value.details
    assert Manifest.load(tmp_path / "c").data == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_crate_builds_offline_after_copy(crates, tmp_path):
    _, res = crates("formation.yaml", ("agents=2",))
    dest = tmp_path / "elsewhere"
    shutil.copytree(res.crate_dir, dest, ignore=shutil.ignore_patterns("target"))
    env = {k: v for k, v in os.environ.items() if k != "CARGO_TARGET_DIR"}
    proc = subprocess.run(
        ["cargo", "build", "--release", "--offline", "--quiet"],
        cwd=dest,
        capture_output=True,
        text=True,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert (dest / "target" / "release" / "server").is_file()
    cargo = (dest / "Cargo.toml").read_text()
    assert "[dependencies]\n\n" in cargo  # std only: no external crates


def test_rendering_is_deterministic(tmp_path):
    spec = spec2()
    digest = "0" * 64
    for out in ("a", "b"):
        csrc = generate_c(build_kernels(spec), "cnmpc_x")
        render_crate(spec, csrc, digest, tmp_path / out)
    files = sorted(
        p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file()
    )
    assert files
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_c_size_does_not_grow_with_agents():
    sizes = [generate_c(build_kernels(spec2(f"agents={na}")), "p").size_bytes for na in (2, 9)]
    assert sizes[0] == sizes[1] and sizes[0] < 100_000


def test_hash_ignores_what_only_the_loops_read():
    """estimator.enabled decides whether loops run the observer the crate always has: toggling
    it keeps the crate; the observer's settings are compiled in and change it."""
    spec = spec2()
    assert problem_hash(spec2("estimator.enabled=true")) == problem_hash(spec)
    assert problem_hash(spec2("estimator.disturbance_std=0.03")) != problem_hash(spec)


def test_adjoint_with_the_rollouts_sin_cos_is_the_full_gradient():
    """stage_adj takes the attitude's sin / cos from stage_fwd instead of evaluating them:
    with them it equals reverse mode through the whole stage (l + lam . x_next)."""
    k = build_kernels(spec2())
    syms = [ca.SX.sym(n, m) for n, m in (("x", 8), ("u", 3), ("up", 3), ("xt", 8), ("ut", 3))]
    d, lam = ca.SX.sym("d", 3), ca.SX.sym("lam", 8)
    x_next, l_stage, _ = k.stage_fwd(*syms, d)
    lagr = l_stage + ca.dot(lam, x_next)
    full = ca.Function("full", [*syms, d, lam], [ca.gradient(lagr, v) for v in syms[:3]])
    rng = np.random.default_rng(3)
    for _ in range(50):
        vals = [rng.normal(size=n) for n in (8, 3, 3, 8, 3, 3, 8)]
        trig = np.array(k.stage_fwd(*vals[:6])[2]).ravel()
        phi, theta = vals[0][6], vals[0][7]
        np.testing.assert_allclose(
            trig, [np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)], rtol=1e-15
        )
        for got, want in zip(k.stage_adj(*vals, trig), full(*vals), strict=True):
            np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-13, atol=1e-13)
