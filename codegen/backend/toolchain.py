"""Cross-builds: check that a Rust target and a C cross toolchain are installed.

:func:`check_target` returns the environment cargo needs for ``cargo build --target TRIPLE``
(the C compiler and archiver build.rs uses, and the linker rustc uses), or raises
:class:`CrossTargetError` saying exactly what to install. Values the user has set already
(``TARGET_CC``, ``CC_<triple>``, ``AR_<triple>``, ``CARGO_TARGET_<TRIPLE>_LINKER``, ...) win.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

from codegen.errors import CrossTargetError

#: Rust triple -> (GNU tool prefix, Debian/Ubuntu package of the C cross compiler).
KNOWN_TARGETS: dict[str, tuple[str, str]] = {
    "aarch64-unknown-linux-gnu": ("aarch64-linux-gnu", "gcc-aarch64-linux-gnu"),
    "armv7-unknown-linux-gnueabihf": ("arm-linux-gnueabihf", "gcc-arm-linux-gnueabihf"),
    "x86_64-unknown-linux-gnu": ("x86_64-linux-gnu", "gcc-x86-64-linux-gnu"),
    "i686-unknown-linux-gnu": ("i686-linux-gnu", "gcc-i686-linux-gnu"),
    "riscv64gc-unknown-linux-gnu": ("riscv64-linux-gnu", "gcc-riscv64-linux-gnu"),
}


def _run(args: list[str]) -> str:
    try:
        proc = subprocess.run(args, capture_output=True, text=True, check=True, timeout=60)
    except (OSError, subprocess.SubprocessError) as e:
        raise CrossTargetError(f"`{' '.join(args)}` failed ({e}): install Rust (rustup.rs)",
                               ["curl https://sh.rustup.rs -sSf | sh"]) from e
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


def rust_target_installed(target: str) -> bool:
    """True when rustc's sysroot has the standard library for `target`."""
    sysroot = Path(_run(["rustc", "--print", "sysroot"]).strip())
    lib = sysroot / "lib" / "rustlib" / target / "lib"
    return lib.is_dir() and any(lib.glob("libstd-*"))


def _env_key(kind: str, target: str) -> list[str]:
    """build.rs's lookup order (as the cc crate): TARGET_X, X_<triple>, X_<triple_with_>."""
    return [f"TARGET_{kind}", f"{kind}_{target}", f"{kind}_{target.replace('-', '_')}"]


def _linker_key(target: str) -> str:
    return f"CARGO_TARGET_{target.upper().replace('-', '_').replace('.', '_')}_LINKER"


def _found(command: str, env: Mapping[str, str]) -> bool:
    words = command.split()
    return bool(words) and shutil.which(words[0], path=env.get("PATH")) is not None


def _tool(kind: str, target: str, env: Mapping[str, str], default: str | None,
          package: str | None, what: str) -> dict[str, str]:
    """The user's setting of tool `kind` (checked), else our default (checked)."""
    keys = _env_key(kind, target)
    for key in keys:
        value = env.get(key, "").strip()
        if value:
            if not _found(value, env):
                raise CrossTargetError(f"{key}={value!r} is set, but {value.split()[0]!r} is "
                                       f"not found on PATH: install it or fix {key}")
            return {key: value}
    us = keys[2]
    if default is None:
        raise CrossTargetError(
            f"no known {what} for target {target}: set {us} (and AR_{target.replace('-', '_')}"
            f", {_linker_key(target)}) to your cross toolchain, e.g. {us}=<prefix>-gcc")
    if not _found(default, env):
        install = [f"apt-get install {package}"] if package else []
        how = f"install it (Debian/Ubuntu: `{install[0]}`)" if install else "install it"
        raise CrossTargetError(f"{what} {default!r} for target {target} not found: {how}, "
                               f"or point {us} at one", install)
    return {us: default}


def check_target(target: str, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for ``cargo build --target TARGET``; CrossTargetError saying what to install.

    Empty for the host triple (build.rs uses `cc` / `ar`). For another triple: the C compiler
    (``CC_<triple>``), archiver (``AR_<triple>``) and linker (``CARGO_TARGET_<TRIPLE>_LINKER``);
    a variable the user set (in `env`, default ``os.environ``) is kept and only checked.
    """
    env = os.environ if env is None else env
    target = target.strip()
    if not target or any(c.isspace() for c in target):
        raise CrossTargetError(f"invalid target triple {target!r}")
    if target == host_triple():
        return {}
    if not rust_target_installed(target):
        if target not in _target_list():
            raise CrossTargetError(f"unknown Rust target {target!r}: see `rustc --print "
                                   "target-list` (e.g. aarch64-unknown-linux-gnu)")
        cmd = f"rustup target add {target}"
        how = (f"run `{cmd}`" if shutil.which("rustup") else
               f"install the rust-std component for it (with rustup: `{cmd}`)")
        raise CrossTargetError(f"the Rust standard library for target {target} is not "
                               f"installed: {how}", [cmd])
    prefix, package = KNOWN_TARGETS.get(target, (None, None))
    out = _tool("CC", target, env, prefix and f"{prefix}-gcc", package, "C cross compiler")
    cc = next(iter(out.values()))
    out |= _tool("AR", target, env, prefix and f"{prefix}-ar",
                 package and package.replace("gcc-", "binutils-", 1), "archiver")
    linker = _linker_key(target)
    if env.get(linker, "").strip():
        if not _found(env[linker], env):
            raise CrossTargetError(f"{linker}={env[linker]!r} is set, but it is not found")
        out[linker] = env[linker]
    else:
        out[linker] = cc.split()[0]  # link with the C cross compiler (gcc drives ld)
    return out


__all__ = ["KNOWN_TARGETS", "CrossTargetError", "check_target", "host_triple",
           "rust_target_installed"]
