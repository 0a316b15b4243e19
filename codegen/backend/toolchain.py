"""Cross-builds: find a Rust toolchain with the target's standard library and a C cross toolchain.

:func:`cross_toolchain` returns what cargo needs for ``cargo build --target TRIPLE``: the rustc
(and its own cargo) whose sysroot holds ``lib/rustlib/<triple>/lib/libstd-*`` -- rustup's, or
Debian's ``rustc-web`` in /usr/bin, or ``RUSTC`` when set -- and the environment for build.rs
(C compiler, archiver) and rustc (linker). Otherwise it raises :class:`CrossTargetError` with
the exact install commands of both routes (rustup online; Debian packages offline). Values the
user has set (``TARGET_CC``, ``CC_<triple>``, ``AR_<triple>``, ``CARGO_TARGET_<TRIPLE>_LINKER``,
``RUSTC``, ``CARGO``) win and are only checked. :func:`qemu_runner` gives the qemu-user command
that runs a cross-built program on this machine (docs/embedding.md). :func:`rust_version_report`
is .ci/run's check that every rustc and cargo it uses is at least :data:`RUST_MIN_VERSION`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from codegen.errors import CrossTargetError

#: The oldest rustc and cargo the generated crate builds with: its Cargo.toml's `rust-version`,
#: the README's Requirements line and .ci/run's version check (tests/test_ci.py compares them).
#: All its targets build with 1.85 (Debian bookworm's rustc-web 1.85); clippy's incompatible_msrv
#: finds no standard-library item newer than 1.77, but no compiler between was tried.
RUST_MIN_VERSION = "1.85"

#: Where Debian's rustc-web and cargo-web live (not first on PATH when rustup is installed).
DEBIAN_RUSTC = "/usr/bin/rustc"


@dataclass(frozen=True)
class TargetInfo:
    """What this machine kind needs to build for, and run, one Rust target."""

    prefix: str  # GNU tool prefix: <prefix>-gcc, <prefix>-ar; sysroot /usr/<prefix>
    gcc_package: str  # Debian package of the C cross compiler
    debian_arch: str | None = None  # dpkg architecture with libstd-rust-web-dev (None: none)
    qemu: str | None = None  # qemu-user binary that runs the target's programs

    @property
    def binutils_package(self) -> str:
        return self.gcc_package.replace("gcc-", "binutils-", 1)


KNOWN_TARGETS: dict[str, TargetInfo] = {
    "aarch64-unknown-linux-gnu": TargetInfo(
        "aarch64-linux-gnu", "gcc-aarch64-linux-gnu", "arm64", "qemu-aarch64"
    ),
    "armv7-unknown-linux-gnueabihf": TargetInfo(
        "arm-linux-gnueabihf", "gcc-arm-linux-gnueabihf", "armhf", "qemu-arm"
    ),
    "x86_64-unknown-linux-gnu": TargetInfo(
        "x86_64-linux-gnu", "gcc-x86-64-linux-gnu", None, "qemu-x86_64"
    ),
    "i686-unknown-linux-gnu": TargetInfo("i686-linux-gnu", "gcc-i686-linux-gnu", None, "qemu-i386"),
    "riscv64gc-unknown-linux-gnu": TargetInfo(
        "riscv64-linux-gnu", "gcc-riscv64-linux-gnu", None, "qemu-riscv64"
    ),
}


@dataclass(frozen=True)
class RustToolchain:
    """A rustc whose sysroot holds the target's standard library, and the cargo to drive it."""

    rustc: str
    cargo: str
    version: str  # `rustc --version`
    sysroot: Path


@dataclass(frozen=True)
class CrossToolchain:
    """Everything `cargo build --target` needs: which cargo to run and its environment."""

    target: str
    rust: RustToolchain
    env: dict[str, str] = field(default_factory=dict)


def _run(args: list[str], env: Mapping[str, str] | None = None) -> str:
    try:
        proc = subprocess.run(
            args,
            capture_output=True,
            text=True,
            check=True,
            timeout=60,
            env=None if env is None else dict(env),
        )
    except (OSError, subprocess.SubprocessError) as e:
        raise CrossTargetError(
            f"`{' '.join(args)}` failed ({e}): install Rust (rustup.rs, or "
            "Debian's `apt-get install rustc-web cargo-web`)",
            ["apt-get install -y rustc-web cargo-web"],
        ) from e
    return proc.stdout


@lru_cache(maxsize=1)
def host_triple() -> str:
    """The triple rustc builds for by default (`rustc -vV`, line `host:`)."""
    for line in _run(["rustc", "-vV"]).splitlines():
        if line.startswith("host:"):
            return line.split(":", 1)[1].strip()
    raise CrossTargetError("cannot read the host triple from `rustc -vV`")


@lru_cache(maxsize=1)
def _target_list() -> frozenset[str]:
    return frozenset(_run(["rustc", "--print", "target-list"]).split())


@lru_cache(maxsize=32)
def _probe(rustc: str) -> tuple[str, Path] | None:
    """(`rustc --version`, sysroot) of one rustc, or None when it does not run."""
    try:
        version = _run([rustc, "--version"]).strip()
        sysroot = Path(_run([rustc, "--print", "sysroot"]).strip())
    except CrossTargetError:
        return None
    return version, sysroot


def has_std(sysroot: Path, target: str) -> bool:
    """True when `sysroot` holds the Rust standard library for `target`."""
    lib = Path(sysroot) / "lib" / "rustlib" / target / "lib"
    return lib.is_dir() and any(lib.glob("libstd-*"))


def rustc_candidates(env: Mapping[str, str] | None = None) -> list[str]:
    """The rustc programs to try, in order: ``RUSTC`` alone when set, else rustc on PATH and
    Debian's /usr/bin/rustc."""
    env = os.environ if env is None else env
    if env.get("RUSTC", "").strip():
        return [env["RUSTC"].strip()]
    out: list[str] = []
    for cand in (shutil.which("rustc", path=env.get("PATH")), DEBIAN_RUSTC):
        if cand and Path(cand).is_file() and cand not in out:
            out.append(cand)
    return out


def _cargo_for(rustc: str, env: Mapping[str, str]) -> str | None:
    """``CARGO`` when set, else the cargo next to `rustc` (the matching one), else PATH's."""
    if env.get("CARGO", "").strip():
        return env["CARGO"].strip()
    sibling = Path(rustc).with_name("cargo")
    if sibling.is_file():
        return str(sibling)
    return shutil.which("cargo", path=env.get("PATH"))


def install_commands(target: str) -> list[str]:
    """The commands that install the Rust standard library (and C tools, qemu) for `target`:
    rustup's (online) first, then Debian's packages (offline-capable mirror) when known."""
    out = [f"rustup target add {target}"]
    info = KNOWN_TARGETS.get(target)
    if info and info.debian_arch:
        a = info.debian_arch
        out.append(
            f"dpkg --add-architecture {a} && apt-get update && apt-get install -y "
            f"rustc-web cargo-web libstd-rust-web-dev:{a} {info.gcc_package} qemu-user"
        )
    return out


def find_rust(target: str, env: Mapping[str, str] | None = None) -> RustToolchain:
    """The first rustc (see :func:`rustc_candidates`) with `target`'s standard library."""
    env = os.environ if env is None else env
    tried: list[str] = []
    for rustc in rustc_candidates(env):
        probed = _probe(rustc)
        if probed is None:
            tried.append(f"{rustc}: does not run")
            continue
        version, sysroot = probed
        if has_std(sysroot, target):
            cargo = _cargo_for(rustc, env)
            if cargo is None:
                raise CrossTargetError(
                    f"{rustc} has the standard library for {target}, but no "
                    "cargo was found next to it or on PATH: install cargo "
                    "(Debian: cargo-web) or set CARGO",
                    ["apt-get install -y cargo-web"],
                )
            return RustToolchain(rustc, cargo, version, sysroot)
        tried.append(f"{rustc} ({version}): no {sysroot}/lib/rustlib/{target}/lib")
    if target not in _target_list():
        raise CrossTargetError(
            f"unknown Rust target {target!r}: see `rustc --print "
            "target-list` (e.g. aarch64-unknown-linux-gnu)"
        )
    install = install_commands(target)
    routes = f"online (rustup): `{install[0]}`"
    if len(install) > 1:
        routes += f"; offline, from Debian packages (rustc in /usr/bin): `{install[1]}`"
    where = "; ".join(tried) or "no rustc found"
    who = "RUSTC" if env.get("RUSTC", "").strip() else "any rustc found"
    raise CrossTargetError(
        f"the Rust standard library for target {target} is not installed for {who} ({where}). "
        f"Install it {routes}; or set RUSTC to a rustc whose sysroot holds "
        f"lib/rustlib/{target}/",
        install,
    )


def rust_target_installed(target: str, env: Mapping[str, str] | None = None) -> bool:
    """True when some rustc (see :func:`rustc_candidates`) has the standard library for
    `target`."""
    try:
        find_rust(target, env)
    except CrossTargetError:
        return False
    return True


def _env_key(kind: str, target: str) -> list[str]:
    """build.rs's lookup order (as the cc crate): TARGET_X, X_<triple>, X_<triple_with_>."""
    return [f"TARGET_{kind}", f"{kind}_{target}", f"{kind}_{target.replace('-', '_')}"]


def linker_key(target: str) -> str:
    """Cargo's variable for the linker of `target`."""
    return f"CARGO_TARGET_{target.upper().replace('-', '_').replace('.', '_')}_LINKER"


def _found(command: str, env: Mapping[str, str]) -> bool:
    words = command.split()
    return bool(words) and shutil.which(words[0], path=env.get("PATH")) is not None


def _tool(
    kind: str,
    target: str,
    env: Mapping[str, str],
    default: str | None,
    package: str | None,
    what: str,
) -> dict[str, str]:
    """The user's setting of tool `kind` (checked), else our default (checked)."""
    keys = _env_key(kind, target)
    for key in keys:
        value = env.get(key, "").strip()
        if value:
            if not _found(value, env):
                raise CrossTargetError(
                    f"{key}={value!r} is set, but {value.split()[0]!r} is "
                    f"not found on PATH: install it or fix {key}"
                )
            return {key: value}
    us = keys[2]
    if default is None:
        raise CrossTargetError(
            f"no known {what} for target {target}: set {us} (and AR_{target.replace('-', '_')}"
            f", {linker_key(target)}) to your cross toolchain, e.g. {us}=<prefix>-gcc"
        )
    if not _found(default, env):
        install = [f"apt-get install {package}"] if package else []
        how = f"install it (Debian/Ubuntu: `{install[0]}`)" if install else "install it"
        raise CrossTargetError(
            f"{what} {default!r} for target {target} not found: {how}, or point {us} at one",
            install,
        )
    return {us: default}


def _c_tools(target: str, env: Mapping[str, str]) -> dict[str, str]:
    """C compiler and archiver for build.rs, and the linker for rustc (the C compiler)."""
    info = KNOWN_TARGETS.get(target)
    out = _tool(
        "CC",
        target,
        env,
        info.prefix + "-gcc" if info else None,
        info.gcc_package if info else None,
        "C cross compiler",
    )
    cc = next(iter(out.values()))
    out |= _tool(
        "AR",
        target,
        env,
        info.prefix + "-ar" if info else None,
        info.binutils_package if info else None,
        "archiver",
    )
    linker = linker_key(target)
    if env.get(linker, "").strip():
        if not _found(env[linker], env):
            raise CrossTargetError(f"{linker}={env[linker]!r} is set, but it is not found")
        out[linker] = env[linker]
    else:
        out[linker] = cc.split()[0]  # link with the C cross compiler (gcc drives ld)
    return out


def _valid(target: str) -> str:
    target = target.strip()
    if not target or any(c.isspace() for c in target):
        raise CrossTargetError(f"invalid target triple {target!r}")
    return target


def cross_toolchain(target: str, env: Mapping[str, str] | None = None) -> CrossToolchain:
    """The toolchain for ``cargo build --target TARGET``; CrossTargetError saying what to
    install. The Rust standard library is checked first: its install lines bring the C cross
    compiler too."""
    env = os.environ if env is None else env
    target = _valid(target)
    rust = find_rust(target, env)
    tools = {} if target == host_triple() else _c_tools(target, env)
    return CrossToolchain(target, rust, {"RUSTC": rust.rustc, **tools})


def check_target(target: str, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for ``cargo build --target TARGET``; CrossTargetError saying what to install.

    Empty for the host triple (build.rs uses `cc` / `ar`). For another triple: ``RUSTC`` (the
    rustc with the target's standard library), the C compiler (``CC_<triple>``), archiver
    (``AR_<triple>``) and linker (``CARGO_TARGET_<TRIPLE>_LINKER``); a variable the user set
    (in `env`, default ``os.environ``) is kept and only checked.
    """
    env = os.environ if env is None else env
    target = _valid(target)
    if target == host_triple():
        return {}
    return cross_toolchain(target, env).env


def qemu_runner(target: str) -> list[str] | None:
    """The qemu-user command prefix that runs `target`'s dynamically linked programs here, or
    None (unknown target, or qemu-user / the cross sysroot not installed).

    ``-L /usr/<prefix>`` finds the target's dynamic loader; ``LD_LIBRARY_PATH`` makes it load
    the libc of the same sysroot. Without it, once Debian's multiarch ``libc6:<arch>`` is
    installed too (libstd-rust-web-dev pulls it in), the host's /etc/ld.so.cache hands the
    cross sysroot's loader the multiarch libc.so.6 of another glibc build, and the first
    ``pthread_create`` loops forever (docs/embedding.md "qemu-user").
    """
    info = KNOWN_TARGETS.get(target)
    if info is None or info.qemu is None or shutil.which(info.qemu) is None:
        return None
    sysroot = Path("/usr") / info.prefix
    if not (sysroot / "lib").is_dir():
        return None
    return [info.qemu, "-L", str(sysroot), "-E", f"LD_LIBRARY_PATH={sysroot / 'lib'}"]


def tool_version(text: str) -> tuple[int, int]:
    """(major, minor) of a ``--version`` line: ``rustc 1.85.0 (4d91de4e4 2025-02-17)``,
    ``cargo 1.96.0-nightly (...)``; ValueError when its second word is no version."""
    words = text.split()
    if len(words) < 2:
        raise ValueError(f"not a version line: {text!r}")
    parts = words[1].split("-")[0].split(".")[:2]
    if len(parts) < 2:
        raise ValueError(f"not a version line: {text!r}")
    return int(parts[0]), int(parts[1])


@dataclass(frozen=True)
class RustVersionReport:
    """What .ci/run prints about its Rust tools, and those older than RUST_MIN_VERSION."""

    lines: list[str]  # `<tool>: <its --version line>`, one per tool checked or shown
    too_old: list[str]  # `<tool> (<its --version line>)`

    def failure(self) -> str | None:
        """The message that fails the run, or None when every rustc and cargo is new enough."""
        if not self.too_old:
            return None
        return (
            f"CI needs rustc and cargo >= {RUST_MIN_VERSION} (the generated crate's "
            f"rust-version); too old: {', '.join(self.too_old)}"
        )


def _version_line(argv: Sequence[str]) -> str:
    out = subprocess.run(list(argv), capture_output=True, text=True, check=True).stdout
    return out.strip()


def rust_version_report(
    run: Callable[[Sequence[str]], str] = _version_line,
    which: Callable[[str], str | None] = shutil.which,
) -> RustVersionReport:
    """The versions of rustc and cargo on PATH and of Debian's (when installed), each compared
    with RUST_MIN_VERSION, and those of cargo clippy and cargo fmt (shown only).

    `run` gives a command's ``--version`` line (a failing command raises), `which` finds
    Debian's tools; both are replaceable so that the comparison is testable without them.
    """
    need = tool_version(f"rustc {RUST_MIN_VERSION}")
    debian_cargo = DEBIAN_RUSTC.replace("rustc", "cargo")
    tools = [["rustc", "--version"], ["cargo", "--version"]]
    tools += [[t, "--version"] for t in (DEBIAN_RUSTC, debian_cargo) if which(t)]
    lines: list[str] = []
    too_old: list[str] = []
    for argv in tools:
        text = run(argv)
        lines.append(f"{argv[0]}: {text}")
        if tool_version(text) < need:
            too_old.append(f"{argv[0]} ({text})")
    for argv in (["cargo", "clippy", "--version"], ["cargo", "fmt", "--version"]):
        lines.append(f"{' '.join(argv[:2])}: {run(argv)}")
    return RustVersionReport(lines, too_old)


__all__ = [
    "DEBIAN_RUSTC",
    "KNOWN_TARGETS",
    "RUST_MIN_VERSION",
    "CrossTargetError",
    "CrossToolchain",
    "RustToolchain",
    "RustVersionReport",
    "TargetInfo",
    "check_target",
    "cross_toolchain",
    "find_rust",
    "has_std",
    "host_triple",
    "install_commands",
    "linker_key",
    "qemu_runner",
    "rust_target_installed",
    "rust_version_report",
    "rustc_candidates",
    "tool_version",
]
