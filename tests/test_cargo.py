"""`cargo test` of a generated crate: solver core unit tests (Rosenbrock, QP, penalty problem),
JSON/protocol/server tests, no allocation in solve, two solvers on two threads."""

import subprocess

import pytest

pytestmark = pytest.mark.crate  # runs cargo in a generated crate


def test_cargo_test_in_generated_crate(crates):
    _, res = crates("formation.yaml", ("agents=2",))
    proc = subprocess.run(
        ["cargo", "test", "--release", "--offline"],
        cwd=res.crate_dir,
        capture_output=True,
        text=True,
        timeout=900,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    for name in (
        "rosenbrock",
        "qp",
        "half_plane",
        "solve_allocates_nothing",
        "two_solvers_on_two_threads_agree_with_one",
    ):
        assert name in out, name
    assert " 0 failed" in out and "FAILED" not in out


def test_generated_crate_is_rustfmt_and_clippy_clean(crates):
    """The crate a user gets is formatted and lint-free: `cargo fmt --check` and
    `cargo clippy --all-targets -- -D warnings` (missing docs are denied by the crate itself)."""
    _, res = crates("formation.yaml", ("agents=2",))
    fmt = subprocess.run(
        ["cargo", "fmt", "--check"], cwd=res.crate_dir, capture_output=True, text=True, timeout=300
    )
    assert fmt.returncode == 0, (fmt.stdout + fmt.stderr)[-4000:]
    clippy = subprocess.run(
        ["cargo", "clippy", "--release", "--offline", "--all-targets", "--", "-D", "warnings"],
        cwd=res.crate_dir,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert clippy.returncode == 0, (clippy.stdout + clippy.stderr)[-4000:]
    lib = (res.crate_dir / "src" / "lib.rs").read_text()
    assert "#![deny(missing_docs)]" in lib
