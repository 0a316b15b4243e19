"""Cross-builds for edge computers (docs/embedding.md "Board workflow"): the toolchain search,
the install lines, and aarch64 / armv7 crates built here and run under qemu-user: solve-stdin,
the C example linked against the static library, and the TCP server (Ping and Run). Results
must agree with the x86-64 host build: same exit status, cost within 1e-6 relative where both
converged, z within 1e-9 where the iteration counts are equal.

Without a cross toolchain these tests skip with the install line, except under CI (``CI=true``
or ``CNMPC_REQUIRE_CROSS=1``, which .ci/run sets): there a missing toolchain fails them. Each
cross crate is built once per session (about 40 s of CPU each).
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codegen.backend.build import BuildError, build, default_crate_dir
from codegen.backend.manifest import binary_path
from codegen.backend.toolchain import (
    KNOWN_TARGETS,
    CrossTargetError,
    cross_toolchain,
    find_rust,
    install_commands,
    qemu_runner,
)
from codegen.runtime import cold_guess
from codegen.runtime.client import Solver as TcpSolver

AARCH64, ARMV7 = "aarch64-unknown-linux-gnu", "armv7-unknown-linux-gnueabihf"
OVERRIDES = ("agents=4", "solver.max_time_ms=null")  # as tests/test_embedding.py: one host crate
REQUIRED = (
    os.environ.get("CI", "").lower() == "true" or os.environ.get("CNMPC_REQUIRE_CROSS") == "1"
)
DEBIAN_ARM64 = (
    "dpkg --add-architecture arm64 && apt-get update && apt-get install -y "
    "rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu qemu-user"
)


# -- toolchain search and messages (no build) -------------------------------------------------
def _fake_rustc(tmp_path: Path, targets: tuple[str, ...], cargo: bool = True) -> Path:
    """A `rustc` script whose sysroot (tmp_path/sysroot) holds the std of `targets`."""
    sysroot = tmp_path / "sysroot"
    for t in targets:
        lib = sysroot / "lib" / "rustlib" / t / "lib"
        lib.mkdir(parents=True)
        (lib / "libstd-0123.rlib").write_text("")
    bindir = tmp_path / "bin"
    bindir.mkdir()
    rustc = bindir / "rustc"
    rustc.write_text(
        f'#!/bin/sh\ncase "$*" in *sysroot*) echo {sysroot};; *) echo "rustc 9.9.9 (fake)";; esac\n'
    )
    rustc.chmod(0o755)
    if cargo:
        (bindir / "cargo").write_text("#!/bin/sh\n")
        (bindir / "cargo").chmod(0o755)
    return rustc


def test_missing_std_gives_both_install_routes(tmp_path):
    rustc = _fake_rustc(tmp_path, ())
    env = {"RUSTC": str(rustc), "PATH": os.environ["PATH"]}
    with pytest.raises(CrossTargetError) as e:
        find_rust(AARCH64, env)
    msg = str(e.value)
    assert f"rustup target add {AARCH64}" in msg and DEBIAN_ARM64 in msg, msg
    assert str(tmp_path / "sysroot" / "lib" / "rustlib" / AARCH64 / "lib") in msg  # where looked
    assert e.value.install == [f"rustup target add {AARCH64}", DEBIAN_ARM64]
    assert install_commands(ARMV7)[1] == (
        "dpkg --add-architecture armhf && apt-get update && apt-get install -y rustc-web "
        "cargo-web libstd-rust-web-dev:armhf gcc-arm-linux-gnueabihf qemu-user"
    )
    # No Debian package for riscv64 here: rustup's line only.
    assert install_commands("riscv64gc-unknown-linux-gnu") == [
        "rustup target add riscv64gc-unknown-linux-gnu"
    ]
    # build() stops with the same message before any work (and leaves nothing behind).
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RUSTC", str(rustc))
        from support.crates import PROBLEMS

        from codegen.spec.loader import load_problem

        spec = load_problem(PROBLEMS / "formation.yaml", list(OVERRIDES))
        with pytest.raises(BuildError, match=re.escape(DEBIAN_ARM64)):
            build(spec, tmp_path / "cross", target=AARCH64)
    assert not (tmp_path / "cross").exists()


def test_the_rustc_with_the_targets_std_and_its_own_cargo_are_used(tmp_path):
    rustc = _fake_rustc(tmp_path, (AARCH64,))
    tools = cross_toolchain(
        AARCH64,
        {
            "RUSTC": str(rustc),
            "PATH": os.environ["PATH"],
            "CC_aarch64_unknown_linux_gnu": "cc",
            "TARGET_AR": "ar",
        },
    )
    assert tools.rust.rustc == str(rustc) and tools.rust.cargo == str(rustc.with_name("cargo"))
    assert tools.rust.version == "rustc 9.9.9 (fake)"
    assert tools.env == {
        "RUSTC": str(rustc),
        "CC_aarch64_unknown_linux_gnu": "cc",
        "TARGET_AR": "ar",
        "CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER": "cc",
    }
    # Found without RUSTC too: Debian's /usr/bin/rustc is searched after PATH's (here: a PATH
    # whose rustc is the fake one).
    path = f"{rustc.parent}:{os.environ['PATH']}"
    assert find_rust(AARCH64, {"PATH": path}).rustc == str(rustc)


def test_a_cross_build_has_a_folder_of_its_own(tmp_path):
    from support.crates import PROBLEMS

    from codegen.spec.loader import load_problem

    spec = load_problem(PROBLEMS / "formation.yaml", list(OVERRIDES))
    assert default_crate_dir(spec, tmp_path) == tmp_path / "formation_4"
    assert default_crate_dir(spec, tmp_path, AARCH64) == tmp_path / f"formation_4-{AARCH64}"


def test_qemu_runner_uses_the_cross_sysroots_own_libc():
    runner = qemu_runner(AARCH64)
    if runner is None:
        why = "qemu-user or the aarch64 sysroot is not installed: " + DEBIAN_ARM64
        if REQUIRED:
            pytest.fail(why)
        pytest.skip(why)
    assert runner == [
        "qemu-aarch64",
        "-L",
        "/usr/aarch64-linux-gnu",
        "-E",
        "LD_LIBRARY_PATH=/usr/aarch64-linux-gnu/lib",
    ]


# -- cross crates, run under qemu-user --------------------------------------------------------
def _unavailable(target: str) -> str | None:
    """Why `target` cannot be built and run here (None: it can)."""
    try:
        cross_toolchain(target)
    except CrossTargetError as e:
        return f"{e} (install: {' ; '.join(e.install)})"
    if qemu_runner(target) is None:
        return f"qemu-user for {target} not installed: apt-get install -y qemu-user"
    return None


@pytest.fixture(scope="session")
def cross_crates(crate_cache, tmp_path_factory):
    """cross(target) -> (spec, BuildResult): one build per target per session."""
    built: dict[str, tuple] = {}

    def get(target: str):
        why = _unavailable(target)
        if why:
            if REQUIRED:
                pytest.fail(f"CI needs the {target} cross toolchain: {why}")
            pytest.skip(why)
        if target not in built:
            spec, _ = crate_cache("formation.yaml", OVERRIDES)
            out = tmp_path_factory.mktemp("cross") / default_crate_dir(spec, Path("."), target).name
            built[target] = (spec, build(spec, out, target=target))
        return built[target]

    return get


@pytest.fixture(scope="session")
def host(crate_cache):
    spec, res = crate_cache("formation.yaml", OVERRIDES)
    return res.crate_dir, res.manifest


def _present(target: str) -> bool:
    return REQUIRED or _unavailable(target) is None


#: aarch64 always (skips with the install line when absent); armv7 when its toolchain is here,
#: or under CI.
TARGETS = [AARCH64] + ([ARMV7] if _present(ARMV7) else [])


def states(man) -> list[np.ndarray]:
    """p for the formation at several distances before the cylinder (some converge, some stop
    at the outer-iteration limit)."""
    offs = {b["name"]: b["offset"] for b in man.data["layout"]["p"]}
    na, out = man.data["agents"], []
    for x, obstacle_y in [(-2.0, 0.0), (0.0, 0.5), (1.2, 0.0), (1.2, 2.0), (1.4, 0.5), (1.6, 0.0)]:
        p = np.zeros(man.data["n_p"])
        for i in range(na):
            y = 0.5 * (i - (na - 1) / 2) + 0.15
            p[offs["x0"] + 8 * i : offs["x0"] + 8 * i + 4] = [x, y, 1.0, 1.0]
            p[offs["u_prev"] + 3 * i : offs["u_prev"] + 3 * i + 3] = [9.82, 0.0, 0.0]
            p[offs["x_ref"] + 8 * i : offs["x_ref"] + 8 * i + 3] = [6.0, y, 1.0]
        p[offs["obstacles"] : offs["obstacles"] + 5] = [3.0, obstacle_y, 1.0, 0.8, 10.0]
        out.append(p)
    return out


def _lines(ps, z0=None, guessed=None) -> str:
    """One line per p, followed by z0 on the lines in `guessed` (default: all when z0)."""

    def row(k, p):
        guess = z0 is not None and (guessed is None or k in guessed)
        v = np.concatenate([p, z0]) if guess else p
        return " ".join(repr(float(x)) for x in v)

    return "".join(row(k, p) + "\n" for k, p in enumerate(ps))


#: glibc's libm on x86-64 picks FMA-compiled sin/cos/exp/... at run time on CPUs with FMA;
#: aarch64's libm uses FMA too, armhf's has none. The host reference for each target uses the
#: matching libm (the crate's own C is compiled without contraction everywhere: build.rs).
HOST_LIBM_ENV = {AARCH64: {}, ARMV7: {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}}


def _host_stdin(host, target, ps, *args, z0=None, guessed=None) -> list[dict]:
    """The host's solve-stdin on the same lines, with the libm variant `target` has."""
    host_dir, host_man = host
    proc = subprocess.run(
        [str(binary_path(host_dir, host_man, "solve-stdin")), "--no-time-limit", *args],
        input=_lines(ps, z0, guessed),
        text=True,
        capture_output=True,
        timeout=120,
        env={**os.environ, **HOST_LIBM_ENV[target]},
    )
    assert proc.returncode == 0, proc.stderr
    return _parse(proc.stdout, 7, 16)


def _parse(out: str, cost_col: int, z_col: int) -> list[dict]:
    """OK lines of solve-stdin / the C example -> status, iterations, cost, z."""
    res = []
    for line in out.splitlines():
        w = line.split()
        assert w and w[0] == "OK", line
        res.append(
            {
                "status": w[1],
                "outer": int(w[2]),
                "inner": int(w[3]),
                "cost": float(w[cost_col]),
                "z": np.array(w[z_col:], dtype=float),
            }
        )
    return res


def _stdin(exe, runner, ps, *args, z0=None, timeout=240) -> str:
    proc = subprocess.run(
        [*runner, str(exe), *args],
        input=_lines(ps, z0),
        text=True,
        capture_output=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def assert_agree(host_res: list[dict], cross_res: list[dict]) -> None:
    """The cross-platform contract (docs/embedding.md "Numerics across architectures")."""
    assert len(host_res) == len(cross_res)
    assert any(h["status"] == "Converged" for h in host_res)
    for k, (h, c) in enumerate(zip(host_res, cross_res, strict=True)):
        assert h["status"] == c["status"], (k, h["status"], c["status"])
        if h["status"] == "Converged":
            assert c["cost"] == pytest.approx(h["cost"], rel=1e-6), k
        if (h["outer"], h["inner"]) == (c["outer"], c["inner"]):
            np.testing.assert_allclose(c["z"], h["z"], rtol=0, atol=1e-9, err_msg=str(k))
    # Without FMA contraction (build.rs: -ffp-contract=off) the iteration counts are the same.
    assert [(h["outer"], h["inner"]) for h in host_res] == [
        (c["outer"], c["inner"]) for c in cross_res
    ]


@pytest.mark.parametrize("target", TARGETS)
def test_solve_stdin_under_qemu_agrees_with_the_host(cross_crates, host, target):
    _, res = cross_crates(target)
    man = res.manifest
    assert man.data["target"] == target
    exe = binary_path(res.crate_dir, man, "solve-stdin")
    assert f"/target/{target}/release/" in str(exe)
    assert _elf_machine(exe) == ELF_MACHINE[target]
    _, host_man = host
    ps = states(host_man)
    ref = _host_stdin(host, target, ps, "--cold")
    got = _parse(_stdin(exe, qemu_runner(target), ps, "--cold", "--no-time-limit"), 7, 16)
    assert_agree(ref, got)


#: ELF e_machine of each target's programs.
ELF_MACHINE = {AARCH64: 183, ARMV7: 40}


def _elf_machine(path: Path) -> int:
    head = Path(path).read_bytes()[:20]
    assert head[:4] == b"\x7fELF", path
    return int.from_bytes(head[18:20], "little")


@pytest.mark.parametrize("target", TARGETS)
def test_static_c_example_under_qemu_agrees_with_the_host(cross_crates, host, target, tmp_path):
    _, res = cross_crates(target)
    crate = res.crate_dir
    cc = KNOWN_TARGETS[target].prefix + "-gcc"
    lib = crate / "target" / target / "release" / "libcnmpc_solver.a"
    exe = tmp_path / "c_example"
    subprocess.run(
        [
            cc,
            "-O2",
            "-std=c11",
            f"-I{crate / 'include'}",
            str(crate / "examples" / "c" / "main.c"),
            str(lib),
            "-lm",
            "-lpthread",
            "-ldl",
            "-o",
            str(exe),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    runner = qemu_runner(target)
    demo = subprocess.run([*runner, str(exe)], capture_output=True, text=True, timeout=240)
    assert demo.returncode == 0, demo.stderr
    assert "two handles on two threads: identical to one thread" in demo.stdout
    # --stdin: cnmpc_solve_next per line with the cold guess; the host's solve-stdin runs the
    # same Session policy (a guess keeps the carried multipliers and penalty).
    _, host_man = host
    ps, z0 = states(host_man)[:4], cold_guess(host_man)
    ref = _host_stdin(host, target, ps, z0=z0)
    got = _parse(_stdin(exe, runner, ps, "--stdin", z0=z0), 4, 6)
    assert_agree(ref, got)


@pytest.mark.parametrize("target", TARGETS)
def test_tcp_server_under_qemu_answers_ping_and_run(cross_crates, host, target):
    _, res = cross_crates(target)
    man = res.manifest
    exe = binary_path(res.crate_dir, man, "server")
    proc = subprocess.Popen(
        [*qemu_runner(target), str(exe), "--ip", "127.0.0.1", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()  # "cnmpc-gen server formation listening on IP:PORT"
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        assert m, (line, proc.poll())
        _, host_man = host
        ps, z0 = states(host_man)[:3], cold_guess(host_man)
        # The server's policy: the first Run with the cold guess, then warm starts; the
        # host's solve-stdin with the same lines runs the same Session policy.
        ref = _host_stdin(host, target, ps, z0=z0, guessed={0})
        s = TcpSolver.connect("127.0.0.1", int(m.group(1)), manifest=man.data, timeout=120)
        assert s.ping() >= 0
        got = [s.solve_raw(ps[0], initial_guess=z0)] + [s.solve_raw(p) for p in ps[1:]]
        assert [g.initial_guess_source for g in got] == ["client", "warm", "warm"]

        def as_dict(a):
            return {
                "status": a.exit_status,
                "outer": a.num_outer_iterations,
                "inner": a.num_inner_iterations,
                "cost": a.cost,
                "z": np.asarray(a.solution),
            }

        assert_agree(ref, [as_dict(a) for a in got])
        s.kill()
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_cross_build_never_replaces_the_host_build(cross_crates, host, tmp_path):
    """Building for the host into a folder holding a cross build (or the reverse) is refused
    unless forced."""
    spec, res = cross_crates(AARCH64)
    with pytest.raises(BuildError, match=f"holds the build for {AARCH64}"):
        build(spec, res.crate_dir)
    host_dir, _ = host
    with pytest.raises(BuildError, match="holds the build for the host"):
        build(spec, host_dir, target=AARCH64)
    assert (host_dir / "manifest.json").is_file() and (res.crate_dir / "manifest.json").is_file()
