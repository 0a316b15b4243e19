"""Embedding the generated crate (docs/embedding.md): Rust examples, the C ABI (static library
and a plain `cc`), the in-process Python binding, cross-target errors and the API docs.

One formation crate (Na = 4, no time limit, so every solve is deterministic) is built per
session; results are compared with solve-stdin for the same p and the same initial guess.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from codegen.backend.build import BuildError, build
from codegen.backend.toolchain import (
    CrossTargetError,
    check_target,
    host_triple,
    rust_target_installed,
)
from codegen.runtime import TRANSPORTS, cold_guess, open_solver
from codegen.runtime.client import Solver as TcpSolver
from codegen.runtime.client import SolverConnectionError, SolverError
from codegen.runtime.inproc import InProcessSolver, InProcessTransport

OVERRIDES = ("agents=4", "solver.max_time_ms=null")
NA = 4


@pytest.fixture(scope="session")
def crate(crates):
    spec, res = crates("formation.yaml", OVERRIDES)
    return spec, res.crate_dir, res.manifest


def states(man, count: int = 3) -> list[np.ndarray]:
    """Parameters p: the formation 1 m before the cylinder, then a little closer each time."""
    offs = {b["name"]: b["offset"] for b in man.data["layout"]["p"]}
    out, na = [], man.data["agents"]
    for k in range(count):
        p = np.zeros(man.data["n_p"])
        for i in range(na):
            y = 0.5 * (i - (na - 1) / 2) + 0.15
            p[offs["x0"] + 8 * i : offs["x0"] + 8 * i + 4] = [1.2 + 0.2 * k, y, 1.0, 1.0]
            p[offs["u_prev"] + 3 * i : offs["u_prev"] + 3 * i + 3] = [9.82, 0.0, 0.0]
            p[offs["x_ref"] + 8 * i : offs["x_ref"] + 8 * i + 3] = [6.0, y, 1.0]
        p[offs["obstacles"] : offs["obstacles"] + 5] = [3.0, 0.0, 1.0, 0.8, 10.0]
        out.append(p)
    return out


def reference(crate_dir, ps, z0) -> list:
    with open_solver("stdin", crate_dir, no_time_limit=True) as s:
        return [s.solve_raw(p, initial_guess=z0) for p in ps]


def run(cmd, cwd, timeout=300, env=None) -> str:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, f"{cmd}: {proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    return proc.stdout


# -- Rust -------------------------------------------------------------------------------------
def test_rust_examples_run(crate):
    _, crate_dir, _ = crate
    cargo = ["cargo", "run", "--release", "--offline", "--quiet", "--example"]
    out = run(cargo + ["solve_once"], crate_dir)
    assert sum(line.startswith("agent ") for line in out.splitlines()) == NA, out
    out = run(cargo + ["mpc_loop", "8"], crate_dir)
    assert "8 steps, slowest solve" in out, out
    out = run(cargo + ["footprint"], crate_dir)
    facts = dict(line.split(" = ", 1) for line in out.splitlines() if " = " in line)
    assert int(facts["heap_bytes_solver_new"]) > 10_000
    assert facts["allocations_in_5_solves"].startswith("0 "), out
    assert 0 < int(facts["stack_bytes_solve"].split()[0]) < 1 << 20, out


def test_cargo_doc_without_warnings(crate):
    _, crate_dir, _ = crate
    env = dict(os.environ, RUSTDOCFLAGS="-D warnings")
    run(["cargo", "doc", "--no-deps", "--offline", "--quiet"], crate_dir, env=env)
    assert (crate_dir / "target" / "doc" / "cnmpc_solver" / "ffi" / "capi" / "index.html").is_file()


# -- C ----------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def c_example(crate):
    spec, crate_dir, _ = crate
    assert shutil.which("cc"), "a C compiler (cc) is a requirement of cnmpc-gen"
    exe = crate_dir / "target" / "release" / "c_example"
    # The documented command (docs/embedding.md), with warnings as errors.
    run(
        [
            "cc",
            "-O2",
            "-std=c11",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-Iinclude",
            "examples/c/main.c",
            "target/release/libcnmpc_solver.a",
            "-lm",
            "-lpthread",
            "-ldl",
            "-o",
            str(exe),
        ],
        crate_dir,
    )
    assert (crate_dir / "include" / f"{spec.name}.h").is_file()
    return exe


def test_c_example_demo_and_two_threads(crate, c_example):
    out = run([str(c_example)], crate[1])
    assert sum(line.startswith("agent ") for line in out.splitlines()) == NA, out
    assert "short p: [3003]" in out
    assert "two handles on two threads: identical to one thread" in out


#: The ctypes type of each C type the header's report struct uses.
C_TO_CTYPES = {
    "int32_t": ctypes.c_int32,
    "uint32_t": ctypes.c_uint32,
    "uint64_t": ctypes.c_uint64,
    "double": ctypes.c_double,
}


def header_report_fields(header: str) -> list[tuple[str, str, int | None]]:
    """(name, C type, array length or None) of `cnmpc_report`'s fields, in header order."""
    import re

    body = re.search(r"typedef struct cnmpc_report \{(.*?)\} cnmpc_report;", header, re.S)
    assert body, "no cnmpc_report in the header"
    text = re.sub(r"/\*.*?\*/", "", body[1], flags=re.S)
    fields = []
    for decl in filter(None, (d.strip() for d in text.split(";"))):
        m = re.fullmatch(r"(\w+)\s+(\w+)(?:\[(\d+)\])?", decl)
        assert m, f"unexpected declaration in cnmpc_report: {decl!r}"
        fields.append((m[2], m[1], int(m[3]) if m[3] else None))
    return fields


def test_ctypes_report_is_the_headers_field_by_field(crate, tmp_path):
    """inproc's ctypes `_Report` has the header's `cnmpc_report` fields: the same names in the
    same order, matching types, and the offsets and size a C compiler gives them."""
    from codegen.runtime.inproc import _Report

    spec, crate_dir, _ = crate
    header = crate_dir / "include" / f"{spec.name}.h"
    fields = header_report_fields(header.read_text())
    assert [f[0] for f in _Report._fields_] == [name for name, _, _ in fields]
    for (name, ctype), (_, c_type, length) in zip(_Report._fields_, fields, strict=True):
        want = C_TO_CTYPES[c_type] if length is None else C_TO_CTYPES[c_type] * length
        assert ctype is want or (
            length is not None and (ctype._type_, ctype._length_) == (want._type_, length)
        ), (name, ctype, c_type, length)
    lines = [
        f'    printf("{name} %zu\\n", offsetof(cnmpc_report, {name}));' for name, _, _ in fields
    ]
    program = tmp_path / "offsets.c"
    program.write_text(
        "#include <stddef.h>\n#include <stdio.h>\n"
        f'#include "{header.name}"\n'
        "int main(void) {\n"
        + "\n".join(lines)
        + '\n    printf("sizeof %zu\\n", sizeof(cnmpc_report));\n    return 0;\n}\n'
    )
    exe = tmp_path / "offsets"
    run(
        ["cc", "-std=c11", "-Wall", "-Werror", f"-I{header.parent}", str(program), "-o", str(exe)],
        tmp_path,
    )
    measured = dict(line.split() for line in run([str(exe)], tmp_path).splitlines())
    ours = {name: getattr(_Report, name).offset for name, _ in _Report._fields_}
    assert {k: int(v) for k, v in measured.items()} == {**ours, "sizeof": ctypes.sizeof(_Report)}


def test_c_example_matches_solve_stdin(crate, c_example):
    _, crate_dir, man = crate
    ps = states(man)
    z0 = cold_guess(man)
    text = "".join(" ".join(repr(float(v)) for v in [*p, *z0]) + "\n" for p in ps)
    text += " ".join("1.0" for _ in range(5)) + "\n"  # wrong length
    proc = subprocess.run(
        [str(c_example), "--stdin"],
        input=text,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    lines = proc.stdout.splitlines()
    assert len(lines) == len(ps) + 1 and lines[-1].startswith("ERR 3003"), proc.stdout
    for line, ref in zip(lines, reference(crate_dir, ps, z0), strict=False):
        tok = line.split()
        assert tok[0] == "OK" and tok[1] == ref.exit_status
        assert (int(tok[2]), int(tok[3])) == (ref.num_outer_iterations, ref.num_inner_iterations)
        z = np.array([float(t) for t in tok[6:]])
        # Same code, same inputs, no time limit: bit-identical.
        np.testing.assert_array_equal(z, ref.solution)


# -- in-process Python ------------------------------------------------------------------------
def test_inprocess_matches_solve_stdin(crate):
    _, crate_dir, man = crate
    ps = states(man)
    z0 = cold_guess(man)
    with InProcessSolver(crate_dir) as s:
        sols = [s.solve_raw(p, initial_guess=z0) for p in ps]
        assert all(sol.initial_guess_source == "client" for sol in sols)
        offs = {b["name"]: b["offset"] for b in man.data["layout"]["p"]}
        block = lambda name: ps[0][offs[name] : offs[name] + 8 * NA].reshape(NA, 8)  # noqa: E731
        s.transport.reset_warm_start()  # a guess keeps carried multipliers: forget them
        typed = s.solve(
            x0=block("x0"),
            u_prev=[[9.82, 0, 0]] * NA,
            x_ref=block("x_ref"),
            obstacles=[(3, 0, 1, 0.8, 10)],
            initial_guess=z0,
        )
    for sol, ref in zip(sols, reference(crate_dir, ps, z0), strict=True):
        assert sol.exit_status == ref.exit_status
        assert sol.num_inner_iterations == ref.num_inner_iterations
        np.testing.assert_array_equal(sol.solution, ref.solution)
        assert sol.cost == pytest.approx(ref.cost, rel=1e-12)
        assert sol.u0.shape == (NA, 3) and sol.inputs.shape == (man.data["horizon"], NA, 3)
    np.testing.assert_array_equal(typed.solution, sols[0].solution)


def test_inprocess_warm_start_and_errors_as_the_client(crate):
    _, crate_dir, man = crate
    p = states(man)[0]
    with (
        InProcessSolver(crate_dir) as s,
        open_solver("stdin", crate_dir, no_time_limit=True) as ref,
    ):
        first, second = s.solve_raw(p), s.solve_raw(p)
        assert (first.initial_guess_source, second.initial_guess_source) == ("cold", "warm")
        r1, r2 = ref.solve_raw(p), ref.solve_raw(p)  # solve-stdin: cold, then shifted
        np.testing.assert_array_equal(first.solution, r1.solution)
        np.testing.assert_array_equal(second.solution, r2.solution)
        assert s.solve_raw(p, cold_start=True).initial_guess_source == "cold"
        # Argument checks are the TCP client's own (same messages).
        tcp = TcpSolver.connect("127.0.0.1", 1, compat=True, manifest=man.data)
        for bad in (p[:-1], np.where(np.arange(p.size) == 3, np.nan, p)):
            messages = []
            for client in (s, tcp):
                with pytest.raises(ValueError) as e:
                    client.solve_raw(bad)
                messages.append(str(e.value))
            assert messages[0] == messages[1]
        # The transport answers errors as the server does (a dict; the Solver raises).
        answer = s.transport.request({"Run": {"parameter": list(p[:-1])}})
        assert answer["type"] == "Error" and answer["code"] == 3003, answer
        assert f"provided {p.size - 1}, expected {p.size}" in answer["message"]
        # An error of the library itself (past the client's checks) comes back the same way.
        answer = s.transport.request({"Run": {"parameter": list(p), "initial_penalty": -1.0}})
        assert answer["type"] == "Error" and answer["code"] != 0, answer
        assert "penalty" in answer["message"], answer
        assert s.solve_raw(p).initial_guess_source == "warm"  # a refused Run changes nothing
        assert s.ping() >= 0
    with pytest.raises(SolverConnectionError):
        s.solve_raw(p)


def test_inprocess_warm_starts_as_the_tcp_server(crate):
    _, crate_dir, man = crate
    ps = states(man, 3)
    calls = [dict(p=ps[0]), dict(p=ps[1]), dict(p=ps[2], cold_start=True), dict(p=ps[2])]
    with InProcessSolver(crate_dir) as ours, TcpSolver.start(crate_dir) as server:
        for kw in calls:
            a, b = ours.solve_raw(**kw), server.solve_raw(**kw)
            assert a.initial_guess_source == b.initial_guess_source
            assert (a.exit_status, a.num_inner_iterations) == (
                b.exit_status,
                b.num_inner_iterations,
            )
            np.testing.assert_array_equal(a.solution, b.solution)
            np.testing.assert_array_equal(a.lagrange_multipliers, b.lagrange_multipliers)


RUNS = [{}, {}, {"cold_start": True}, {}, {"guess": True}, {}]


@pytest.mark.parametrize("kind", [k for k in TRANSPORTS if k != "inproc"])
def test_every_transport_answers_as_inproc(crate, kind):
    """The same Runs (cold, warm, warm, cold_start, client guess, warm) through tcp,
    tcp-oneshot and stdin give the in-process answers: identical z, iteration counts, status,
    guess source, cost and violation left (no time limit, so every solve is deterministic)."""
    _, crate_dir, man = crate
    ps = states(man, len(RUNS))
    z0 = cold_guess(man) * 1.001
    answers = {}
    for k in ("inproc", kind):
        with open_solver(k, crate_dir) as s:
            assert s.transport.name == k
            answers[k] = [
                s.solve_raw(
                    p,
                    initial_guess=z0 if run.get("guess") else None,
                    cold_start=run.get("cold_start", False),
                )
                for p, run in zip(ps, RUNS, strict=True)
            ]
    for a, b in zip(answers["inproc"], answers[kind], strict=True):
        assert (
            a.exit_status,
            a.num_outer_iterations,
            a.num_inner_iterations,
            a.initial_guess_source,
        ) == (b.exit_status, b.num_outer_iterations, b.num_inner_iterations, b.initial_guess_source)
        np.testing.assert_array_equal(a.solution, b.solution)
        assert a.cost == pytest.approx(b.cost, rel=1e-12)
        assert a.f_inf_norm == pytest.approx(b.f_inf_norm, rel=1e-12, abs=1e-300)
        assert (a.num_unreachable, a.num_violated, a.max_depth) == (
            b.num_unreachable,
            b.num_violated,
            b.max_depth,
        )
        if kind != "stdin":  # solve-stdin does not print the work counters
            assert a.num_gradient_evaluations > a.num_inner_iterations
            assert (a.num_gradient_evaluations, a.num_cost_evaluations) == (
                b.num_gradient_evaluations,
                b.num_cost_evaluations,
            )
    sources = [a.initial_guess_source for a in answers[kind]]
    assert sources == ["cold", "warm", "cold", "warm", "client", "warm"]


def test_stdin_transport_refuses_what_solve_stdin_cannot_take(crate):
    _, crate_dir, man = crate
    p = states(man, 1)[0]
    with open_solver("stdin", crate_dir) as s:
        with pytest.raises(SolverError, match="initial_penalty") as e:
            s.solve_raw(p, initial_penalty=5.0)
        assert e.value.code == 1000
        answer = s.transport.request({"Run": {"parameter": [1.0] * 5}})  # solve-stdin's ERR
        assert answer["type"] == "Error" and answer["code"] == 3003, answer
        assert s.ping() >= 0
        s.kill()
        with pytest.raises(SolverConnectionError, match="closed"):
            s.ping()


def test_cold_guess_is_the_crates_cold_start(crate):
    _, crate_dir, man = crate
    t = InProcessTransport(crate_dir)
    z = np.zeros(man.data["n_z"])
    assert t._lib.cnmpc_cold_start(_ptr(z), z.size) == 0
    np.testing.assert_array_equal(cold_guess(man), z)
    np.testing.assert_array_equal(cold_guess(man.data), z)
    t.close()


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def test_inprocess_two_solvers_on_two_threads(crate):
    _, crate_dir, man = crate
    ps = states(man, 2)
    z0 = cold_guess(man)
    alone = []
    for p in ps:
        with InProcessSolver(crate_dir) as s:
            alone.append(s.solve_raw(p, initial_guess=z0).solution)
    together: list = [None, None]

    def work(k: int) -> None:
        with InProcessSolver(crate_dir) as s:
            together[k] = s.solve_raw(ps[k], initial_guess=z0).solution

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a, b)


# -- cross-builds -----------------------------------------------------------------------------
def _uninstalled_target() -> str:
    for t in (
        "aarch64-unknown-linux-gnu",
        "armv7-unknown-linux-gnueabihf",
        "riscv64gc-unknown-linux-gnu",
    ):
        if t != host_triple() and not rust_target_installed(t):
            return t
    raise AssertionError("every candidate cross target is installed: add an uninstalled one")


def test_cross_target_missing_rust_std_is_a_clear_error(crate, tmp_path):
    target = _uninstalled_target()
    with pytest.raises(CrossTargetError, match=f"rustup target add {target}") as e:
        check_target(target)
    assert e.value.install[0] == f"rustup target add {target}"  # then Debian's, when known
    with pytest.raises(CrossTargetError, match="unknown Rust target"):
        check_target("no-such-target")
    assert check_target(host_triple()) == {}
    # The build stops with the same message before any work (and leaves nothing behind).
    spec, _, _ = crate
    with pytest.raises(BuildError, match=f"rustup target add {target}"):
        build(spec, tmp_path / "cross", target=target)
    assert not (tmp_path / "cross").exists()


def test_cross_c_compiler_defaults_and_user_values(monkeypatch, tmp_path):
    import codegen.backend.toolchain as cross

    fake = cross.RustToolchain("/opt/rust/rustc", "/opt/rust/cargo", "rustc 9.9", Path("/opt"))
    monkeypatch.setattr(cross, "find_rust", lambda t, env=None: fake)
    target = "aarch64-unknown-linux-gnu"
    with pytest.raises(CrossTargetError, match="apt-get install gcc-aarch64-linux-gnu") as e:
        check_target(target, {"PATH": str(tmp_path)})  # nothing on PATH
    assert e.value.install == ["apt-get install gcc-aarch64-linux-gnu"]
    with pytest.raises(CrossTargetError, match="CC_aarch64_unknown_linux_gnu='nope-gcc'"):
        check_target(target, {"CC_aarch64_unknown_linux_gnu": "nope-gcc"})
    # User-set values win (here the host's cc / ar stand in for a cross toolchain).
    env = check_target(
        target, {"CC_aarch64_unknown_linux_gnu": "cc -O2", "AR_aarch64_unknown_linux_gnu": "ar"}
    )
    assert env == {
        "RUSTC": "/opt/rust/rustc",
        "CC_aarch64_unknown_linux_gnu": "cc -O2",
        "AR_aarch64_unknown_linux_gnu": "ar",
        "CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER": "cc",
    }
    if shutil.which("aarch64-linux-gnu-gcc") and shutil.which("aarch64-linux-gnu-ar"):
        assert check_target(target, {}) == {
            "RUSTC": "/opt/rust/rustc",
            "CC_aarch64_unknown_linux_gnu": "aarch64-linux-gnu-gcc",
            "AR_aarch64_unknown_linux_gnu": "aarch64-linux-gnu-ar",
            "CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER": "aarch64-linux-gnu-gcc",
        }
    with pytest.raises(CrossTargetError, match="set CC_x86_64_unknown_freebsd"):
        check_target("x86_64-unknown-freebsd", {})


def test_inprocess_loads_a_rebuilt_crate_from_the_same_path(crate, crates, tmp_path):
    """The dynamic loader returns the library already loaded from a path even after a rebuild
    replaced the file; InProcessSolver must load the new one (not fail, not use the old)."""
    from codegen.runtime.inproc import library_path

    def install(src_dir, dest):
        shutil.rmtree(dest, ignore_errors=True)
        lib = library_path(src_dir)
        rel = lib.relative_to(src_dir.resolve())
        (dest / rel.parent).mkdir(parents=True)
        shutil.copyfile(src_dir / "manifest.json", dest / "manifest.json")
        shutil.copyfile(lib, dest / rel)

    _, four_dir, four = crate
    _, two = crates("formation.yaml", ("agents=2",))
    dest = tmp_path / "crate"
    install(four_dir, dest)
    p4 = states(four)[0]
    with InProcessSolver(dest) as s:
        assert s.dims.agents == 4
        assert s.solve_raw(p4).solution.size == four.data["n_z"]
    install(two.crate_dir, dest)  # "rebuilt" in place: another problem at the same path
    with InProcessSolver(dest) as s:
        assert s.dims.agents == 2
        assert s.transport._lib.cnmpc_problem_hash().decode() == two.manifest.problem_hash
        sol = s.solve_raw(states(two.manifest)[0])
        assert sol.solution.size == two.manifest.data["n_z"]
    install(four_dir, dest)  # and back
    with InProcessSolver(dest) as s:
        assert s.dims.agents == 4 and s.solve_raw(p4).solution.size == four.data["n_z"]


def test_python_error_codes_are_the_crates(crate):
    """The client's protocol error codes (used by the Python transports) equal the crate's
    one table, as its rendered C header states it."""
    import re

    from codegen.runtime import client as C

    _, crate_dir, _ = crate
    header = next((crate_dir / "include").glob("*.h")).read_text()
    defined = {m[0]: int(m[1]) for m in re.findall(r"#define CNMPC_ERR_(\w+) (\d+)", header)}
    for name in ("INVALID_ARGUMENT", "INITIAL_GUESS", "MULTIPLIERS", "SOLVER", "PARAMETER"):
        assert getattr(C, f"ERR_{name}") == defined[name], name
    assert {
        "parameter",
        "initial_guess",
        "initial_lagrange_multipliers",
        "initial_penalty",
        "cold_start",
        "omit_multipliers",
    } == C.RUN_MEMBERS


def test_python_exit_statuses_are_the_crates(crate):
    """The client's exit-status table, in code order, is the crate's: `cnmpc_exit_status_name`
    of the built library names code k as EXIT_STATUSES[k] and the code past the last as ""."""
    from codegen.runtime.client import EXIT_STATUSES
    from codegen.runtime.inproc import library_path

    _, crate_dir, man = crate
    lib = ctypes.CDLL(str(library_path(crate_dir, man.data)))
    name = lib.cnmpc_exit_status_name
    name.restype, name.argtypes = ctypes.c_char_p, [ctypes.c_int32]
    names = [name(code).decode() for code in range(len(EXIT_STATUSES) + 1)]
    assert names == [*EXIT_STATUSES, ""]


# -- threads ----------------------------------------------------------------------------------
def test_threads_leave_every_answer_bit_identical(crate):
    """The same Runs with 1, 2 and 3 solver threads, in-process, over TCP and through
    solve-stdin (--threads):
    identical solutions, multipliers and iteration counts; the default below 40 agents is 1."""
    _, crate_dir, man = crate
    ps = states(man, len(RUNS))
    answers = {}
    for kind, threads in (("inproc", 1), ("inproc", 2), ("inproc", 3), ("tcp", 2), ("stdin", 2)):
        with open_solver(kind, crate_dir, threads=threads) as s:
            if kind == "inproc":
                assert s.transport.threads == threads
            answers[kind, threads] = [
                s.solve_raw(p, cold_start=run.get("cold_start", False))
                for p, run in zip(ps, RUNS, strict=True)
            ]
    ref = answers["inproc", 1]
    for key, got in answers.items():
        for a, b in zip(ref, got, strict=True):
            assert (a.exit_status, a.num_inner_iterations) == (
                b.exit_status,
                b.num_inner_iterations,
            ), key
            np.testing.assert_array_equal(a.solution, b.solution)
            if key[0] != "stdin":  # solve-stdin prints no multipliers
                np.testing.assert_array_equal(a.lagrange_multipliers, b.lagrange_multipliers)
            assert a.cost == pytest.approx(b.cost, rel=1e-12), key
    with open_solver("inproc", crate_dir) as s:
        assert s.transport.threads == 1 == s.transport._lib.cnmpc_default_threads()


def test_bad_thread_counts_are_clear_errors(crate):
    _, crate_dir, man = crate
    with InProcessSolver(crate_dir) as s:
        for bad in (0, 65, -1):
            with pytest.raises(SolverError, match="threads") as e:
                s.transport.set_threads(bad)
            assert e.value.code == 1000
        with pytest.raises(ValueError, match="threads"):
            s.transport.set_threads("2")
        assert s.transport.threads == 1
        assert s.solve_raw(states(man, 1)[0]).exit_status  # still solving
    release = crate_dir / "target" / "release"
    for bad in ("0", "65", "x"):
        for binary, extra in (("server", ["--port", "0"]), ("solve-stdin", [])):
            proc = subprocess.run(
                [str(release / binary), *extra, "--threads", bad],
                capture_output=True,
                text=True,
                input="",
            )
            assert proc.returncode == 2 and "--threads" in proc.stderr, (binary, proc.stderr)
