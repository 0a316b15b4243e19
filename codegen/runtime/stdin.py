"""A minimal driver: the crate's `solve-stdin` binary behind a Python object.

Used by tests and `cnmpc-gen solve` (the TCP client is the deployment path). One process is
started per StdinSolver and kept for many solves, so warm starts carry over as in a controller.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from codegen.backend.manifest import Manifest, binary_path, read_manifest


class SolveFailed(RuntimeError):
    """The solver refused a request; `code` is the OpEn-style error code."""

    def __init__(self, code: int, message: str):
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class StdinResult:
    """One solve: status, statistics and the solution z."""

    exit_status: str
    outer_iterations: int
    inner_iterations: int
    norm_fpr: float
    f_inf: float
    f2: float
    cost: float
    penalty: float
    solve_time_ms: float
    violations: dict[str, float]
    z: np.ndarray
    agents: int

    def first_inputs(self) -> np.ndarray:
        """Inputs to apply now, (Na, 3)."""
        return self.z[: 3 * self.agents].reshape(self.agents, 3)


def cold_guess(man: Manifest) -> np.ndarray:
    """Hover input, clamped into the bounds, for every agent and step."""
    inputs = man.data["spec"]["inputs"]
    g = man.data["spec"]["model"]["g"]
    ref = inputs["reference"] or [g, 0.0, 0.0]
    u = np.clip(np.asarray(ref, float), inputs["min"], inputs["max"])
    return np.tile(u, man.data["n_z"] // 3)


class StdinSolver:
    """Run `solve-stdin` of a built crate; use as a context manager."""

    def __init__(self, crate_dir: Path, no_time_limit: bool = False):
        self.crate_dir = Path(crate_dir)
        self.manifest = read_manifest(self.crate_dir)
        exe = binary_path(self.crate_dir, self.manifest, "solve-stdin")
        if not exe.is_file():
            raise FileNotFoundError(f"{exe} is missing: build the crate first (cnmpc-gen build)")
        args = [str(exe)] + (["--no-time-limit"] if no_time_limit else [])
        self._proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True, bufsize=1)

    def __enter__(self) -> StdinSolver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()

    def solve(self, p, z0=None, cold: bool = False) -> StdinResult:
        """Solve at p; z0 = initial guess (None: shifted previous solution, or cold)."""
        man = self.manifest.data
        p = np.asarray(p, dtype=float).reshape(-1)
        if z0 is None and cold:
            z0 = cold_guess(self.manifest)
        vals = list(p) if z0 is None else list(p) + list(np.asarray(z0, float).reshape(-1))
        self._proc.stdin.write(" ".join(repr(float(v)) for v in vals) + "\n")
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError("solve-stdin exited unexpectedly")
        tok = line.split()
        if tok[0] == "ERR":
            raise SolveFailed(int(tok[1]), " ".join(tok[2:]))
        num = [float(t) for t in tok[2:]]
        z = np.asarray(num[11:])
        if z.size != man["n_z"]:
            raise RuntimeError(f"solve-stdin returned {z.size} values, expected {man['n_z']}")
        return StdinResult(
            exit_status=tok[1], outer_iterations=int(num[0]), inner_iterations=int(num[1]),
            norm_fpr=num[2], f_inf=num[3], f2=num[4], cost=num[5], penalty=num[6],
            solve_time_ms=num[7] * 1e3,
            violations={"obstacle": num[8], "separation": num[9], "rate": num[10]},
            z=z, agents=man["agents"])
