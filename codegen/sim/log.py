"""The record of one closed-loop flight (:class:`SimLog`) and its file, ``log.json``.

Everything a summary, a figure or a replay needs; written atomically, read back exactly.
:class:`StepRecorder` collects a flight as it happens (the loop feeds it once per step) and
builds the SimLog at the end.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from codegen.runtime.client import NO_ANSWER
from codegen.spec.layout import ND, NU, NX, Layout
from codegen.spec.models import ProblemSpec

LOG_NAME = "log.json"


_ARRAYS = (
    "t",
    "x",
    "u",
    "x_ref",
    "u_prev0",
    "obstacles",
    "solve_time_ms",
    "roundtrip_ms",
    "outer_iterations",
    "inner_iterations",
    "f_inf",
)


@dataclass
class SimLog:
    """Everything a closed-loop run produced; K steps, Na agents.

    ``x`` is the plant's TRUE state (every safety and tracking figure uses it);
    ``x_measured`` is what the controller was sent, when it differs (measurement noise, a
    realistic plant: docs/plant.md), else None (also in logs written before it). ``u[k]``
    was applied from ``t[k]`` to ``t[k+1]`` and computed with reference ``x_ref[k]``.
    ``obstacles`` are the nominal rows (ox, oy, oz, r, l) sent to the solver (it adds its
    planning margin itself).
    ``disturbance[k]`` is the observer's estimate sent with step k (None: zeros).
    ``recovered[k]`` is True when step k was flown on the fallback plan (the solver gave no
    usable answer: docs/simulation.md, "Faults"); logs written before it load as all False.
    """

    t: np.ndarray  # (K+1,) s
    x: np.ndarray  # (K+1, Na, 8)
    u: np.ndarray  # (K, Na, 3)
    x_ref: np.ndarray  # (K, Na, 8)
    u_prev0: np.ndarray  # (Na, 3): u_prev before the first step (hover)
    obstacles: np.ndarray  # (n_obstacles, 5)
    solve_time_ms: np.ndarray  # (K,) as reported by the solver
    roundtrip_ms: np.ndarray  # (K,) wall time of the request, transport included
    outer_iterations: np.ndarray  # (K,)
    inner_iterations: np.ndarray  # (K,)
    f_inf: np.ndarray  # (K,) ||F(z)||_inf at the solution
    exit_status: list[str]  # (K,)
    problem: dict  # ProblemSpec.to_dict() of the spec that ran (scenario included)
    scenario: dict
    seed: int
    transport: str
    versions: dict = field(default_factory=dict)
    crate: dict = field(default_factory=dict)  # crate_dir, problem_hash, solver settings
    wall_time_s: float = 0.0
    recovered: list[bool] = field(default_factory=list)  # (K,)
    #: (K, N, Na, 3) predicted positions of every step's plan (j = 1..N), when logged
    #: (``simulate(..., log_predictions=True)``); NaN for a step without a plan.
    predictions: np.ndarray | None = None
    #: (K+1, Na, 8) measured states sent to the controller; None: the true states ``x``.
    x_measured: np.ndarray | None = None
    #: the plant that was flown (codegen.sim.plants.Plant.describe()); None in older logs.
    plant: dict | None = None
    #: (K, Na, 3) disturbance estimate sent with step k (p's disturbance block) when the
    #: observer ran (``estimator.enabled``); None: zeros were sent.
    disturbance: np.ndarray | None = None
    #: (K,) gradient evaluations of every step's solve (its work, independent of the
    #: machine's speed; 0 for a step without an answer); None in older logs and for
    #: controllers that do not report it.
    grad_evaluations: np.ndarray | None = None
    #: (K,) the violation every step's plan left, as its answer reports it (protocol.md): the
    #: worst depth inside the planning sets (`max_depth`: m inside a cylinder, rad of rate
    #: excess; NaN for a step without an answer) and the number of terms deeper than the
    #: infeasibility tolerance (`num_violated`; 0 without an answer). None in older logs and
    #: for controllers that do not report them. Not part of :meth:`fingerprint`.
    max_depth: np.ndarray | None = None
    num_violated: np.ndarray | None = None
    #: (K+1, M, 7) every obstacle's TRUE row (ox, oy, oz, r, l, vx, vy) at t[k]: where it
    #: was when state x[k] was (moving obstacles: docs/simulation.md); None in older logs
    #: (the obstacles stood at ``obstacles``).
    obstacles_true: np.ndarray | None = None
    #: (K, M, 7) the obstacle rows step k was sent (``scenario.obstacle_prediction``: still
    #: sends zero velocities); None in older logs (``obstacles``, still).
    obstacles_sent: np.ndarray | None = None
    #: (K+1, Na) who was in the swarm at t[k] (step k's mask; p's inactive flags are its
    #: negation); None in older logs (all active).
    active: np.ndarray | None = None
    #: (K, N+1, Na, 8) the reference window step k was sent (a trajectory build's
    #: reference_trajectory block); None for a set-point build and in older logs.
    windows: np.ndarray | None = None
    #: every scenario event that happened, in order (codegen.sim.world.EventOutcome.to_dict:
    #: step, t, agent, action, position, refused, message); [] in older logs.
    events: list[dict] = field(default_factory=list)

    @property
    def refused_joins(self) -> list[dict]:
        """The events of :attr:`events` that were joins refused (the agent stayed out)."""
        return [e for e in self.events if e.get("refused")]

    def active_mask(self) -> np.ndarray:
        """(K+1, Na) bool: :attr:`active`, or all True for a log without it (per-step rows,
        K of them, are read with the last repeated for the state after the last step)."""
        if self.active is None:
            return np.ones(self.x.shape[:2], dtype=bool)
        act = np.asarray(self.active, dtype=bool)
        if act.shape[0] == self.steps and self.steps:
            act = np.concatenate([act, act[-1:]])
        return act

    def obstacle_rows(self) -> np.ndarray:
        """(K+1, M, 7) the obstacles' true rows at every t[k]: :attr:`obstacles_true`, or
        the nominal rows standing still for a log without it (per-step rows, K of them, are
        read with the last advanced one step at its velocity for the state after it)."""
        if self.obstacles_true is not None:
            rows = np.asarray(self.obstacles_true, float)
            rows = np.concatenate([rows, np.zeros((*rows.shape[:2], 7 - rows.shape[2]))], 2)
            if rows.shape[0] == self.steps and self.steps:
                last = rows[-1:].copy()
                last[..., :2] += last[..., 5:7] * float(self.t[-1] - self.t[-2])
                rows = np.concatenate([rows, last])
            return rows
        rows = np.zeros((self.obstacles.shape[0], 7))
        rows[:, :5] = self.obstacles
        return np.repeat(rows[None], self.x.shape[0], axis=0)

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def agents(self) -> int:
        return int(self.x.shape[1])

    def fingerprint(self) -> str:
        """A hash of what was flown: true states, inputs, exit statuses and iteration counts
        (outer, inner). Equal for bit-identical flights, whatever the transport or timing."""
        h = hashlib.sha256()
        for arr, dtype in (
            (self.x, "<f8"),
            (self.u, "<f8"),
            (self.outer_iterations, "<i8"),
            (self.inner_iterations, "<i8"),
        ):
            h.update(np.ascontiguousarray(arr, dtype=dtype).tobytes())
        h.update("\n".join(self.exit_status).encode())
        return h.hexdigest()[:16]

    def spec(self) -> ProblemSpec:
        """The problem that ran, validated again from the stored dict."""
        from codegen.spec.loader import spec_from_dict

        return spec_from_dict(self.problem, "<log>")

    def parameters(self, layout: Layout) -> list[np.ndarray]:
        """The parameter p the controller sent at every step (packed by ``layout``): the
        measured states when logged, else the states, with the step's inputs before it, the
        obstacle rows as sent, the inactive flags and the reference window (when logged)."""
        ps = []
        x_sent = self.x if self.x_measured is None else self.x_measured
        for k in range(self.steps):
            u_prev = self.u_prev0 if k == 0 else self.u[k - 1]
            d = None if self.disturbance is None else self.disturbance[k]
            obs = self.obstacles if self.obstacles_sent is None else self.obstacles_sent[k]
            off = None if self.active is None else (~self.active[k].astype(bool)).astype(float)
            win = None if self.windows is None else self.windows[k]
            ps.append(
                layout.pack_p(
                    x_sent[k],
                    u_prev,
                    self.x_ref[k],
                    obs,
                    d,
                    inactive=off,
                    reference_trajectory=win,
                )
            )
        return ps

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = _json_array(v) if isinstance(v, np.ndarray) else v
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SimLog:
        kw = dict(d)
        k = len(kw["exit_status"])
        shapes = {"obstacles": (-1, 5), "u_prev0": (-1, NU)}
        for name in _ARRAYS:
            arr = np.asarray(kw[name], dtype=float)
            if name in shapes:
                arr = arr.reshape(shapes[name])
            if name in ("outer_iterations", "inner_iterations"):
                arr = arr.astype(int)
            kw[name] = arr
        kw["recovered"] = [bool(v) for v in kw.get("recovered", [False] * k)]
        if kw.get("predictions") is not None:
            na = kw["u_prev0"].shape[0]
            # null (a step without a plan) becomes NaN: numpy converts None so for dtype float
            kw["predictions"] = np.asarray(kw["predictions"], dtype=float).reshape(k, -1, na, 3)
        for name, dtype in (("grad_evaluations", int), ("num_violated", int)):
            if kw.get(name) is not None:
                kw[name] = np.asarray(kw[name], dtype=dtype)
        if kw.get("max_depth") is not None:  # null (NaN: a step without an answer) -> NaN
            kw["max_depth"] = np.asarray(kw["max_depth"], dtype=float)
        if kw.get("disturbance") is not None:
            kw["disturbance"] = np.asarray(kw["disturbance"], dtype=float).reshape(k, -1, 3)
        n_obs, na = kw["obstacles"].shape[0], kw["u_prev0"].shape[0]
        world = {
            "obstacles_true": (k + 1, n_obs, 7),
            "obstacles_sent": (k, n_obs, 7),
            "windows": (k, -1, na, NX),
        }
        for name, shape in world.items():
            if kw.get(name) is not None:
                kw[name] = np.asarray(kw[name], dtype=float).reshape(shape)
        if kw.get("active") is not None:
            kw["active"] = np.asarray(kw["active"], dtype=bool).reshape(k + 1, na)
        kw["events"] = list(kw.get("events") or [])
        if kw.get("x_measured") is not None:
            xm = np.asarray(kw["x_measured"], dtype=float)
            kw["x_measured"] = xm.reshape(kw["x"].shape)
        if k == 0:
            na = kw["u_prev0"].shape[0]
            kw["u"] = kw["u"].reshape(0, na, NU)
            kw["x_ref"] = kw["x_ref"].reshape(0, na, NX)
        return cls(**kw)

    def save(self, out_dir: str | Path) -> Path:
        """Write ``out_dir/log.json`` (created if needed); returns its path."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / LOG_NAME
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.to_dict(), allow_nan=False) + "\n")
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> SimLog:
        """Read a log written by :meth:`save` (a log.json file or the folder holding it)."""
        p = Path(path)
        if p.is_dir():
            p = p / LOG_NAME
        return cls.from_dict(json.loads(p.read_text()))


@dataclass(frozen=True)
class StepRecord:
    """What one closed-loop step k produced (Na agents)."""

    x: np.ndarray  # (Na, 8) true state after the step (at t[k+1])
    x_measured: np.ndarray  # (Na, 8) state measured after the step
    u: np.ndarray  # (Na, 3) input applied from t[k] to t[k+1]
    x_ref: np.ndarray  # (Na, 8) reference the step was solved with
    disturbance: np.ndarray  # (Na, 3) disturbance estimate sent with the step
    roundtrip_ms: float  # wall time of the request, transport included
    delay_s: float  # input delay the plant flew the step with
    solve_time_ms: float  # as reported by the solver; 0 without an answer
    outer_iterations: int
    inner_iterations: int
    grad_evaluations: int | None  # None: the controller does not report its work
    max_depth: float | None  # the answer's; NaN without an answer, None: not reported
    num_violated: int | None  # the answer's; 0 without an answer, None: not reported
    f_inf: float  # ||F(z)||_inf at the solution; NaN when not reported
    exit_status: str  # NO_ANSWER when the solver gave no answer
    recovered: bool  # flown on the fallback plan
    prediction: np.ndarray | None  # (N, Na, 3) the plan's positions, when logged
    obstacles_sent: np.ndarray  # (M, 7) the obstacle rows the step was sent
    obstacles_true: np.ndarray  # (M, 7) the obstacles' true rows after the step (t[k+1])
    active: np.ndarray  # (Na,) who is in the swarm after the step (t[k+1])
    window: np.ndarray | None  # (N+1, Na, 8) the reference window sent (trajectory builds)


def _float_or_nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def _float_or_none(v: Any) -> float | None:
    return None if v is None else float(v)


def _int_or_none(v: Any) -> int | None:
    return None if v is None else int(v)


def _column(values: list[Any], dtype: type) -> np.ndarray | None:
    """The per-step values as an array; None when any step's is None (not reported)."""
    return None if any(v is None for v in values) else np.asarray(values, dtype)


class StepRecorder:
    """A flight's steps as they happen: the loop calls :meth:`record` once per step and
    :meth:`finish` once, which builds the :class:`SimLog` (its arrays, shapes and dtypes)."""

    def __init__(
        self,
        ts: float,
        x0: np.ndarray,
        x_measured0: np.ndarray,
        u_prev0: np.ndarray,
        obstacles: np.ndarray,
        horizon: int,
        predictions: bool = False,
        disturbance: bool = False,
        obstacles_true: np.ndarray | None = None,
        active: np.ndarray | None = None,
    ):
        """`x0`, `x_measured0`: the (Na, 8) true and measured states before the first step;
        `u_prev0` the (Na, 3) input before it; `obstacles` the (n, 5) nominal rows sent;
        `horizon` N (the plans' length); `predictions` / `disturbance`: whether the log keeps
        the plans and the disturbance estimates; `obstacles_true` the (n, 7) true rows and
        `active` the (Na,) mask before the first step (None: `obstacles` still, all in)."""
        self.ts = ts
        self.x0 = np.array(x0, dtype=float)
        self.x_measured0 = np.array(x_measured0, dtype=float)
        self.u_prev0 = np.array(u_prev0, dtype=float)
        self.obstacles = obstacles
        self.horizon = horizon
        self.predictions = predictions
        self.disturbance = disturbance
        na, n_obs = self.x0.shape[0], np.asarray(obstacles).reshape(-1, 5).shape[0]
        if obstacles_true is None:
            obstacles_true = np.zeros((n_obs, 7))
            obstacles_true[:, :5] = np.asarray(obstacles, float).reshape(-1, 5)
        self.obstacles_true0 = np.array(obstacles_true, float).reshape(n_obs, 7)
        self.active0 = np.ones(na, bool) if active is None else np.array(active, bool)
        self.steps: list[StepRecord] = []

    @property
    def agents(self) -> int:
        return int(self.x0.shape[0])

    def record(
        self,
        *,
        x: np.ndarray,
        x_measured: np.ndarray,
        u: np.ndarray,
        x_ref: np.ndarray,
        disturbance: np.ndarray,
        roundtrip_ms: float,
        delay_s: float,
        answer: Any,
        recovered: bool,
        prediction: np.ndarray | None = None,
        obstacles_sent: np.ndarray | None = None,
        obstacles_true: np.ndarray | None = None,
        active: np.ndarray | None = None,
        window: np.ndarray | None = None,
    ) -> StepRecord:
        """Record one step; `answer` is the solver's ``Solution`` or None (no answer: the step
        flew the fallback plan); `obstacles_sent` the (M, 7) rows sent, `obstacles_true` the
        true rows and `active` the mask after the step (None: as before it), `window` the
        reference window sent (None: none). Arrays are copied."""
        still = self.obstacles_true0 if not self.steps else self.steps[-1].obstacles_true
        mask = self.active0 if not self.steps else self.steps[-1].active
        r = answer
        step = StepRecord(
            x=np.array(x, dtype=float),
            x_measured=np.array(x_measured, dtype=float),
            u=np.array(u, dtype=float),
            x_ref=np.array(x_ref, dtype=float),
            disturbance=np.array(disturbance, dtype=float),
            roundtrip_ms=float(roundtrip_ms),
            delay_s=delay_s,
            solve_time_ms=r.solve_time_ms if r is not None else 0.0,
            outer_iterations=int(r.num_outer_iterations) if r is not None else 0,
            inner_iterations=int(r.num_inner_iterations) if r is not None else 0,
            grad_evaluations=0 if r is None else r.num_gradient_evaluations,
            max_depth=math.nan if r is None else _float_or_none(r.max_depth),
            num_violated=0 if r is None else _int_or_none(r.num_violated),
            f_inf=_float_or_nan(r.f_inf_norm if r is not None else None),
            exit_status=r.exit_status if r is not None else NO_ANSWER,
            recovered=bool(recovered),
            prediction=prediction,
            obstacles_sent=np.array(still if obstacles_sent is None else obstacles_sent, float),
            obstacles_true=np.array(still if obstacles_true is None else obstacles_true, float),
            active=np.array(mask if active is None else active, bool),
            window=None if window is None else np.array(window, float),
        )
        self.steps.append(step)
        return step

    def finish(
        self,
        *,
        problem: dict,
        scenario: dict,
        seed: int,
        transport: str,
        versions: dict,
        crate: dict,
        wall_time_s: float,
        plant: dict,
        events: list[dict] | None = None,
    ) -> SimLog:
        """The SimLog of the steps recorded; the log's `plant` (a copy of the plant's
        description) gains ``delays_s`` when any step flew with an input delay."""
        st, k, na = self.steps, len(self.steps), self.agents
        delays = [s.delay_s for s in st]
        if any(delays):
            plant = {**plant, "delays_s": delays}
        x_true = np.stack([self.x0, *(s.x for s in st)])
        x_seen = np.stack([self.x_measured0, *(s.x_measured for s in st)])
        return SimLog(
            t=np.arange(k + 1) * self.ts,
            x=x_true,
            u=np.asarray([s.u for s in st], float).reshape(k, na, NU),
            x_ref=np.asarray([s.x_ref for s in st], float).reshape(k, na, NX),
            u_prev0=self.u_prev0,
            obstacles=self.obstacles,
            solve_time_ms=np.asarray([s.solve_time_ms for s in st], float),
            roundtrip_ms=np.asarray([s.roundtrip_ms for s in st], float),
            outer_iterations=np.asarray([s.outer_iterations for s in st], int),
            inner_iterations=np.asarray([s.inner_iterations for s in st], int),
            grad_evaluations=_column([s.grad_evaluations for s in st], int),
            max_depth=_column([s.max_depth for s in st], float),
            num_violated=_column([s.num_violated for s in st], int),
            f_inf=np.asarray([s.f_inf for s in st], float),
            exit_status=[s.exit_status for s in st],
            problem=problem,
            scenario=scenario,
            seed=seed,
            transport=transport,
            versions=versions,
            crate=crate,
            wall_time_s=wall_time_s,
            recovered=[s.recovered for s in st],
            predictions=(
                np.asarray([s.prediction for s in st], float).reshape(k, self.horizon, na, 3)
                if self.predictions
                else None
            ),
            x_measured=None if np.array_equal(x_seen, x_true) else x_seen,
            plant=plant,
            disturbance=(
                np.asarray([s.disturbance for s in st], float).reshape(k, na, ND)
                if self.disturbance
                else None
            ),
            **self._world(events),
        )

    def _world(self, events: list[dict] | None) -> dict[str, Any]:
        """The log's fields of the world the flight flew in (codegen.sim.world)."""
        st, k, n_obs = self.steps, len(self.steps), self.obstacles_true0.shape[0]
        windows = [s.window for s in st]
        return {
            "obstacles_true": np.stack([self.obstacles_true0, *(s.obstacles_true for s in st)]),
            "obstacles_sent": np.asarray([s.obstacles_sent for s in st], float).reshape(
                k, n_obs, 7
            ),
            "active": np.stack([self.active0, *(s.active for s in st)]),
            "windows": (
                np.asarray(windows, float) if k and all(w is not None for w in windows) else None
            ),
            "events": list(events or []),
        }


def run_dir(
    spec: ProblemSpec,
    scenario: str | None = None,
    seed: int | None = None,
    controller: str = "crate",
    root: Path = Path("runs"),
    plant: str | None = None,
) -> Path:
    """The default folder of a run: ``runs/<name>_<agents>`` with ``_<scenario>`` when a
    scenario was chosen, ``_s<seed>`` when a noise seed was, and ``_<controller>`` for any
    controller but the built solver, so that runs of different kinds never overwrite each
    other while the plain ``cnmpc-gen simulate problem.yaml`` keeps its short name."""
    name = f"{spec.name}_{spec.agents}"
    if scenario:
        name += "_" + "".join(
            ch if ch.isalnum() or ch in "-_" else "-" for ch in Path(scenario).stem
        )
    if seed is not None:
        name += f"_s{seed}"
    if controller != "crate":
        name += f"_{controller}"
    if plant and plant != "model":
        name += "_" + "".join(ch if ch.isalnum() else "-" for ch in plant)
    return root / name


def _json_array(v: np.ndarray) -> Any:
    """An array as nested lists for strict JSON, non-finite floats as None: :func:`json_ready`
    of ``v.tolist()``, vectorised (a 200-agent log with predictions has 5.4 M numbers)."""
    if v.dtype.kind != "f":
        return json_ready(v.tolist())
    bad = ~np.isfinite(v)
    if not bad.any():
        return v.tolist()
    out = v.astype(object)
    out[bad] = None
    return out.tolist()


def json_ready(v: Any) -> Any:
    """Nested lists and dicts with non-finite floats replaced by None (strict JSON)."""
    if isinstance(v, dict):
        return {k: json_ready(x) for k, x in v.items()}
    if isinstance(v, list):
        return [json_ready(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def load(path: str | Path) -> SimLog:
    """:meth:`SimLog.load`."""
    return SimLog.load(path)
