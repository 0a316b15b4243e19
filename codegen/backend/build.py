"""Building a crate: generate, render, cargo build, manifest; cached and atomic.

The whole crate is produced in a temporary sibling folder and moved into place only after cargo
succeeded, so a failed build leaves the previous crate untouched. An unchanged problem (same
content hash: spec, generator version, templates, CasADi and rustc versions) is not rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca

from codegen import __version__
from codegen.backend.c_code import generate_c
from codegen.backend.manifest import (
    MANIFEST_NAME,
    Manifest,
    binary_path,
    make_manifest,
)
from codegen.backend.render import crate_name, render_crate, symbol_prefix, templates_digest
from codegen.backend.toolchain import RUST_MIN_VERSION, CrossToolchain, cross_toolchain
from codegen.errors import BuildError
from codegen.spec.models import ProblemSpec
from codegen.symbolic.kernels import build_kernels

Progress = Callable[[str, float], None]
DEFAULT_ROOT = Path("generated")


@dataclass
class BuildResult:
    """Where the crate is, whether it came from the cache, and how long each stage took."""

    crate_dir: Path
    manifest: Manifest
    cached: bool
    stages: dict[str, float] = field(default_factory=dict)


@lru_cache(maxsize=1)
def rustc_version() -> str:
    """`rustc --version`, or a BuildError saying what to install."""
    try:
        out = subprocess.run(["rustc", "--version"], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError) as e:
        raise BuildError(
            f"rustc not found: install Rust (cargo and rustc >= {RUST_MIN_VERSION}) to build the "
            "generated crate"
        ) from e
    return out.stdout.strip()


def problem_hash(spec: ProblemSpec, target: str | None = None, rustc: str | None = None) -> str:
    """Content hash of everything the crate depends on (`rustc`: the version string of the
    compiler used, default the one on PATH)."""
    crate_relevant = {k: v for k, v in spec.to_dict().items() if k != "scenario"}
    # Only the loops read estimator.enabled (the crate always has the observer): toggling it
    # must not rebuild the crate.
    crate_relevant["estimator"] = {
        k: v for k, v in crate_relevant["estimator"].items() if k != "enabled"
    }
    payload = {
        "spec": crate_relevant,
        "generator": __version__,
        "templates": templates_digest(),
        "casadi": str(getattr(ca, "__version__", "unknown")),
        "rustc": rustc or rustc_version(),
        "target": target,
    }
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def default_crate_dir(
    spec: ProblemSpec, root: Path = DEFAULT_ROOT, target: str | None = None
) -> Path:
    """generated/<name>_<agents>, or generated/<name>_<agents>-<triple> for a build with an
    explicit target (so a cross build never replaces the host build)."""
    return root / (f"{spec.name}_{spec.agents}" + (f"-{target}" if target else ""))


def is_cached(crate_dir: Path, digest: str) -> Manifest | None:
    """The manifest of an up-to-date complete build in crate_dir, else None."""
    try:
        man = Manifest.load(crate_dir)
    except (OSError, ValueError, KeyError):
        return None
    if man.problem_hash != digest:
        return None
    bins = [binary_path(crate_dir, man, b) for b in man.binaries]
    return man if bins and all(b.is_file() for b in bins) else None


def cargo_build(
    crate_dir: Path,
    target: str | None = None,
    extra_env: dict[str, str] | None = None,
    cargo: str = "cargo",
) -> None:
    """`cargo build --release --offline` in crate_dir; BuildError with cargo's full output."""
    cmd = [cargo, "build", "--release", "--offline", "--quiet"]
    if target:
        cmd += ["--target", target]
    env = dict(os.environ)
    env["CARGO_TARGET_DIR"] = str(Path(crate_dir).resolve() / "target")
    env.update(extra_env or {})
    try:
        proc = subprocess.run(cmd, cwd=crate_dir, capture_output=True, text=True, env=env)
    except OSError as e:
        raise BuildError("cargo not found: install Rust (cargo) to build the crate") from e
    if proc.returncode != 0:
        raise BuildError(
            f"cargo build failed (exit {proc.returncode}) in {crate_dir}", proc.stdout + proc.stderr
        )


def build(
    spec: ProblemSpec,
    crate_dir: Path | None = None,
    force: bool = False,
    target: str | None = None,
    progress: Progress | None = None,
) -> BuildResult:
    """Build the crate for `spec` into crate_dir (default generated/<name>_<agents>)."""
    report = progress or (lambda stage, secs: None)
    stages: dict[str, float] = {}

    def stage(name: str, t0: float) -> float:
        now = time.perf_counter()
        stages[name] = now - t0
        report(name, now - t0)
        return now

    crate_dir = Path(crate_dir) if crate_dir else default_crate_dir(spec, target=target)
    t = time.perf_counter()
    tools = cross_toolchain(target) if target else None
    digest = problem_hash(spec, target, tools.rust.version if tools else None)
    _refuse_other_target(crate_dir, target, force)
    if not force:
        man = is_cached(crate_dir, digest)
        if man is not None:
            stage("cached", t)
            return BuildResult(crate_dir, man, True, stages)
    t_start = t
    kernels = build_kernels(spec)
    t = stage("casadi", t)
    csrc = generate_c(kernels, symbol_prefix(spec, digest))
    t = stage("cgen", t)

    crate_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{crate_dir.name}.tmp-", dir=crate_dir.parent))
    try:
        render_crate(spec, csrc, digest, tmp)
        t = stage("render", t)
        cargo_build(
            tmp, target, tools.env if tools else None, tools.rust.cargo if tools else "cargo"
        )
        t = stage("cargo", t)
        man = make_manifest(
            spec,
            digest,
            csrc,
            crate_name(spec),
            target,
            _rustc_used(tools),
            time.perf_counter() - t_start,
        )
        man.write(tmp)
        _swap_into_place(tmp, crate_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return BuildResult(crate_dir, Manifest.load(crate_dir), False, stages)


def _rustc_used(tools: CrossToolchain | None) -> str:
    return tools.rust.version if tools else rustc_version()


def _refuse_other_target(crate_dir: Path, target: str | None, force: bool) -> None:
    """BuildError when crate_dir holds a build for another target (unless `force`): a cross
    build must not silently replace a host build, nor the reverse."""
    try:
        built_for = Manifest.load(crate_dir).data.get("target")
    except (OSError, ValueError, KeyError):
        return
    if built_for != target and not force:

        def name(t: str | None) -> str:
            return t or "the host"

        raise BuildError(
            f"{crate_dir} holds the build for {name(built_for)}; building for "
            f"{name(target)} there would replace it: choose another output folder "
            "(the default has one per target) or force the rebuild"
        )


def _swap_into_place(tmp: Path, crate_dir: Path) -> None:
    """Replace crate_dir by tmp with two renames (the old crate survives until the second)."""
    old = None
    if crate_dir.exists():
        old = crate_dir.with_name(f".{crate_dir.name}.old-{os.getpid()}-{time.time_ns()}")
        os.replace(crate_dir, old)
    try:
        os.replace(tmp, crate_dir)
    except OSError:
        if old is not None:
            os.replace(old, crate_dir)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


__all__ = [
    "MANIFEST_NAME",
    "BuildError",
    "BuildResult",
    "build",
    "default_crate_dir",
    "problem_hash",
    "rustc_version",
]
