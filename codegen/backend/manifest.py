"""manifest.json: what a built crate is, read by tools and clients instead of guessing."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca

from codegen import __version__
from codegen.backend.c_code import CSource
from codegen.runtime.client.manifest import MANIFEST_NAME, read_manifest
from codegen.spec.layout import Layout
from codegen.spec.models import ProblemSpec

#: Binaries of the crate (cargo [[bin]] names) that a complete build has.
BINARIES = ("server", "solve-stdin")


@dataclass(frozen=True)
class Manifest(Mapping[str, Any]):
    """The parsed manifest; `data` is the whole JSON object, which the manifest also is as a
    read-only mapping (so the client's ``Solver`` and ``cold_guess`` take either)."""

    data: dict

    @classmethod
    def load(cls, crate_dir: Path) -> Manifest:
        """Read CRATE_DIR/manifest.json with the client's reader (:func:`read_manifest`:
        OSError / ValueError when missing or broken)."""
        return cls(read_manifest(crate_dir))

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.data)

    def __len__(self) -> int:
        return len(self.data)

    @property
    def name(self) -> str:
        return self.data["name"]

    @property
    def problem_hash(self) -> str:
        return self.data["problem_hash"]

    @property
    def binaries(self) -> dict[str, str]:
        return self.data["binaries"]

    @property
    def layout(self) -> Layout:
        kind = self.data.get("layout", {}).get("reference", "setpoint")
        return Layout(
            self.data["agents"],
            self.data["horizon"],
            self.data["obstacle_capacity"],
            kind == "trajectory",
        )

    def write(self, crate_dir: Path) -> None:
        """Write atomically (temporary file + rename)."""
        path = Path(crate_dir) / MANIFEST_NAME
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.data, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)


def binary_path(crate_dir: Path, man: Manifest, name: str) -> Path:
    """Absolute path of binary `name` of the crate in crate_dir."""
    return (Path(crate_dir) / man.binaries[name]).resolve()


def make_manifest(
    spec: ProblemSpec,
    problem_hash: str,
    csrc: CSource,
    crate: str,
    target: str | None,
    rustc: str,
    build_seconds: float,
) -> Manifest:
    """The manifest of a crate built from `spec`."""
    lay = Layout.from_spec(spec)
    rel = Path("target") / (target or "") / "release"
    data = {
        "name": spec.name,
        "crate": crate,
        "agents": spec.agents,
        "horizon": spec.horizon.N,
        "ts": spec.horizon.ts,
        "n_z": lay.n_z,
        "n_p": lay.n_p,
        "n_f": lay.n_f,
        "obstacle_capacity": spec.obstacles.capacity,
        "layout": lay.as_dict(),
        "solver": spec.to_dict()["solver"],
        "server": {
            **spec.to_dict()["server"],
            # the limit in force (a null server.max_request_bytes: by size)
            "max_request_bytes": lay.max_request_bytes(spec.server.max_request_bytes),
            "binary": str(rel / "server"),
        },
        "binaries": {b: str(rel / b) for b in BINARIES},
        "libraries": {
            "cdylib": str(rel / "libcnmpc_solver.so"),
            "staticlib": str(rel / "libcnmpc_solver.a"),
            "header": f"include/{spec.name}.h",
        },
        "problem_hash": problem_hash,
        "spec": spec.to_dict(),
        "target": target,
        "c_size_bytes": csrc.size_bytes,
        "build_seconds": round(build_seconds, 3),
        "versions": {
            "cnmpc-gen": __version__,
            "casadi": str(getattr(ca, "__version__", "unknown")),
            "rustc": rustc,
        },
    }
    return Manifest(data)
