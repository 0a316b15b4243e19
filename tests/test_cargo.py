"""`cargo test` of a generated crate: solver core unit tests (Rosenbrock, QP, penalty problem),
JSON/protocol/server tests, no allocation in solve, two solvers on two threads."""

import subprocess


def test_cargo_test_in_generated_crate(crates):
    _, res = crates("formation.yaml", ("agents=2",))
    proc = subprocess.run(["cargo", "test", "--release", "--offline"], cwd=res.crate_dir,
                          capture_output=True, text=True, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    for name in ("rosenbrock", "qp", "half_plane", "solve_allocates_nothing",
                 "two_solvers_on_two_threads_agree_with_one"):
        assert name in out, name
    assert " 0 failed" in out and "FAILED" not in out
