"""The z / p / F layouts of docs/model.md: the one place that defines orders and offsets.

Everything that packs or unpacks vectors (the OCP, the rendered Rust constants, the manifest,
the clients, the simulator and the tests) derives its indices from :class:`Layout`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from codegen.runtime.client.protocol import default_max_request_bytes

if TYPE_CHECKING:
    from codegen.spec.models import ProblemSpec

NX = 8  #: states per agent: px, py, pz, vx, vy, vz, phi, theta
NU = 3  #: inputs per agent: T, phi_ref, theta_ref
NO = 5  #: values per obstacle: ox, oy, oz, r, l
ND = 3  #: disturbance values per agent: the acceleration offset d in v' (m/s^2)
NRATE = 4  #: rate terms per agent and step
NV = 2  #: velocity values per obstacle slot: vx, vy (m/s)
STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "phi", "theta")
INPUT_NAMES = ("T", "phi_ref", "theta_ref")
OBSTACLE_FIELDS = ("ox", "oy", "oz", "r", "l")
FAMILIES = ("obstacle", "separation", "rate")


@dataclass(frozen=True)
class Block:
    """A named contiguous block of a flat vector."""

    name: str
    offset: int
    length: int
    shape: tuple[int, ...]

    @property
    def stop(self) -> int:
        return self.offset + self.length

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "offset": self.offset,
            "length": self.length,
            "shape": list(self.shape),
        }


@dataclass(frozen=True)
class Layout:
    """Dimensions and vector layouts for Na agents, horizon N and obstacle capacity M;
    `trajectory`: p ends with a reference state per stage and agent (``reference.kind``)."""

    agents: int
    horizon: int
    capacity: int
    trajectory: bool = False

    @classmethod
    def from_spec(cls, spec: ProblemSpec) -> Layout:
        """The layout of a problem: its agents, horizon N, obstacle capacity, reference kind."""
        return cls(spec.agents, spec.horizon.N, spec.obstacles.capacity, spec.reference.trajectory)

    # -- dimensions -------------------------------------------------------------------------
    @property
    def n_z(self) -> int:
        return NU * self.horizon * self.agents

    @property
    def n_pairs(self) -> int:
        return self.agents * (self.agents - 1) // 2

    @property
    def n_f_obstacle(self) -> int:
        return self.horizon * self.agents * self.capacity

    @property
    def n_f_separation(self) -> int:
        return self.horizon * self.n_pairs

    @property
    def n_f_rate(self) -> int:
        return self.horizon * self.agents * NRATE

    @property
    def n_f(self) -> int:
        return self.n_f_obstacle + self.n_f_separation + self.n_f_rate

    def max_request_bytes(self, configured: int | None = None) -> int:
        """The server's request limit: `configured` (``server.max_request_bytes``), or for
        None the room a Run carrying p, an initial guess and initial multipliers at full
        precision needs (at least 1 MiB; 16.9 MB at 200 agents)."""
        if configured is not None:
            return int(configured)
        return default_max_request_bytes(self.n_p, self.n_z, self.n_f)

    # -- blocks -----------------------------------------------------------------------------
    @property
    def p_blocks(self) -> tuple[Block, ...]:
        na, m = self.agents, self.capacity
        sizes: tuple[tuple[str, tuple[int, ...]], ...] = (
            ("x0", (na, NX)),
            ("u_prev", (na, NU)),
            ("x_ref", (na, NX)),
            ("obstacles", (m, NO)),
            ("disturbance", (na, ND)),
            ("obstacle_velocity", (m, NV)),
            ("inactive", (na,)),
        )
        if self.trajectory:
            sizes += (("reference_trajectory", (self.horizon + 1, na, NX)),)
        blocks, off = [], 0
        for name, shape in sizes:
            length = int(np.prod(shape))
            blocks.append(Block(name, off, length, shape))
            off += length
        return tuple(blocks)

    @property
    def n_p(self) -> int:
        return self.p_blocks[-1].stop

    def p_block(self, name: str) -> Block:
        for b in self.p_blocks:
            if b.name == name:
                return b
        raise KeyError(name)

    @property
    def f_blocks(self) -> tuple[Block, ...]:
        n, na, m = self.horizon, self.agents, self.capacity
        ob = Block("obstacle", 0, self.n_f_obstacle, (n, na, m))
        sep = Block("separation", ob.stop, self.n_f_separation, (n, self.n_pairs))
        rate = Block("rate", sep.stop, self.n_f_rate, (n, na, NRATE))
        return (ob, sep, rate)

    def pairs(self) -> list[tuple[int, int]]:
        """Agent pairs (i < l) in the order of the separation block."""
        return [(i, k) for i in range(self.agents) for k in range(i + 1, self.agents)]

    # -- z ----------------------------------------------------------------------------------
    def z_index(self, step: int, agent: int, k: int) -> int:
        """Index in z of input k of `agent` at prediction step `step` (time-major)."""
        return (step * self.agents + agent) * NU + k

    def z_to_inputs(self, z: np.ndarray) -> np.ndarray:
        """z (3 N Na) -> array (N, Na, 3)."""
        return np.asarray(z, dtype=float).reshape(self.horizon, self.agents, NU)

    def inputs_to_z(self, u: np.ndarray) -> np.ndarray:
        """array (N, Na, 3) -> z."""
        return np.asarray(u, dtype=float).reshape(-1).copy()

    # -- p ----------------------------------------------------------------------------------
    def pack_p(
        self,
        x0,
        u_prev,
        x_ref,
        obstacles=None,
        disturbance=None,
        *,
        obstacle_velocity=None,
        inactive=None,
        reference_trajectory=None,
    ) -> np.ndarray:
        """Assemble p from (Na,8), (Na,3), (Na,8) arrays, up to M obstacle rows, the (Na,3)
        disturbance estimate (None: zeros, no offset), up to M obstacle velocity rows
        (vx, vy; None: still), the (Na,) inactive flags (None: all active) and, in a
        trajectory layout, the (N+1, Na, 8) reference window (None: zeros).

        Obstacle rows are (ox, oy, oz, r, l), or (ox, oy, oz, r, l, vx, vy) carrying their
        velocity; missing rows are inactive (all zero). Raises ValueError naming the
        argument on a shape mismatch or a bad value.
        """
        p = np.zeros(self.n_p)
        if disturbance is None:
            disturbance = np.zeros((self.agents, ND))
        blocks = [("x0", x0), ("u_prev", u_prev), ("x_ref", x_ref), ("disturbance", disturbance)]
        if inactive is not None:
            flags = np.asarray(inactive, dtype=float)
            if flags.shape == (self.agents,) and not np.all((flags == 0) | (flags == 1)):
                raise ValueError(f"inactive: values must be 0 or 1, got {flags.tolist()}")
            blocks.append(("inactive", flags))
        if reference_trajectory is not None:
            if not self.trajectory:
                raise ValueError(
                    "reference_trajectory: this layout has no reference_trajectory block "
                    "(reference.kind is setpoint)"
                )
            blocks.append(("reference_trajectory", reference_trajectory))
        for name, value in blocks:
            b = self.p_block(name)
            arr = np.asarray(value, dtype=float)
            if arr.shape != b.shape:
                raise ValueError(f"{name}: expected shape {b.shape}, got {arr.shape}")
            p[b.offset : b.stop] = arr.reshape(-1)
        rows = self._rows("obstacles", obstacles, (NO, NO + NV), "(ox, oy, oz, r, l[, vx, vy])")
        ob = self.p_block("obstacles")
        p[ob.offset : ob.offset + rows.shape[0] * NO] = rows[:, :NO].reshape(-1)
        vel = rows[:, NO:] if rows.shape[1] > NO else np.zeros((rows.shape[0], NV))
        if obstacle_velocity is not None:
            if rows.shape[1] > NO:
                raise ValueError("obstacle_velocity: given twice (7-value obstacle rows too)")
            vel = self._rows("obstacle_velocity", obstacle_velocity, (NV,), "(vx, vy)")
        vb = self.p_block("obstacle_velocity")
        p[vb.offset : vb.offset + vel.size] = vel.reshape(-1)
        return p

    def _rows(self, name: str, value, widths: tuple[int, ...], fields: str) -> np.ndarray:
        """Up to M rows of one of `widths` values as a 2-D array (None: no rows)."""
        rows = np.zeros((0, widths[0])) if value is None else np.asarray(value, dtype=float)
        if rows.size == 0:
            rows = rows.reshape(0, widths[0])
        if rows.ndim != 2 or rows.shape[1] not in widths:
            raise ValueError(f"{name}: expected rows of values {fields}, got shape {rows.shape}")
        if rows.shape[0] > self.capacity:
            raise ValueError(
                f"{name}: {rows.shape[0]} given, the capacity built is {self.capacity}"
            )
        return rows

    def unpack_p(self, p: np.ndarray) -> dict[str, np.ndarray]:
        """Inverse of :meth:`pack_p`: block name -> array of the block's shape."""
        p = np.asarray(p, dtype=float)
        return {b.name: p[b.offset : b.stop].reshape(b.shape) for b in self.p_blocks}

    def as_dict(self) -> dict:
        """The layout section of the manifest."""
        return {
            "z": {
                "length": self.n_z,
                "order": "time-major",
                "index": "z[(j * agents + i) * 3 + k]",
                "inputs": list(INPUT_NAMES),
            },
            "p": [b.as_dict() for b in self.p_blocks],
            "f": [b.as_dict() for b in self.f_blocks],
            "states": list(STATE_NAMES),
            "obstacle_fields": list(OBSTACLE_FIELDS),
            "obstacle_velocity_fields": ["vx", "vy"],
            "reference": "trajectory" if self.trajectory else "setpoint",
            "disturbance_fields": ["dx", "dy", "dz"],
            "pairs": [list(pr) for pr in self.pairs()],
        }
