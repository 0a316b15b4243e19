"""The validated problem specification: frozen dataclasses, one per problem-file section.

Every default here is a default of ``docs/model.md``. These classes only *normalise*
types (ints become floats where a float is declared, lists become tuples) so that ``to_dict()``
and therefore the content hash do not depend on how a number was written. Value constraints
(positivity, lengths, min < max, ...) live in the schema table of :mod:`codegen.spec.loader`;
build specs from user input with ``load_problem`` / ``spec_from_dict`` / ``validate_spec``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from functools import cache
from typing import Any

Vec3 = tuple[float, float, float]
Positions = tuple[Vec3, ...]  # one (x, y, z) per agent, agent order


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Normalise ``value`` to the annotated type ``hint``; raise TypeError if impossible."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in typing.get_args(hint):
            return None
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        return _coerce(value, inner[0], where)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{where}: expected a float, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{where}: expected an int, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise TypeError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            raise TypeError(f"{where}: expected a sequence, got {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise TypeError(f"{where}: expected {len(args)} values, got {len(value)}")
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in pairs)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint) and not isinstance(value, hint):
        raise TypeError(f"{where}: expected {hint.__name__}, got {value!r}")
    return value


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _plain(obj: Any) -> Any:
    """Recursively turn dataclasses/tuples into JSON-ready dicts/lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_plain(v) for v in obj]
    return obj


class _Spec:
    """Shared behaviour: type normalisation, ``to_dict`` and nested ``replace``."""

    def __post_init__(self) -> None:
        hints = _hints(type(self))  # type: ignore[arg-type]
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            where = f"{type(self).__name__}.{f.name}"
            object.__setattr__(self, f.name, _coerce(getattr(self, f.name), hints[f.name], where))

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable dict (field order; tuples become lists)."""
        return _plain(self)

    def replace(self, **changes: Any):
        """Copy with fields changed; ``a__b=v`` changes field ``b`` of nested section ``a``.

        Not validated: pass the result through ``problem_file.validate_spec`` if the values
        come from a user.
        """
        direct: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            head, sep, rest = key.partition("__")
            if sep:
                nested.setdefault(head, {})[rest] = value
            else:
                direct[key] = value
        for head, sub in nested.items():
            base = direct.get(head, getattr(self, head))
            if not isinstance(base, _Spec):
                raise TypeError(f"{type(self).__name__}.{head} is not a section")
            direct[head] = base.replace(**sub)
        return dataclasses.replace(self, **direct)  # type: ignore[type-var]


@dataclass(frozen=True)
class ModelSpec(_Spec):
    """MAV model parameters (docs/model.md, "Agents and model")."""

    g: float = 9.82  # gravity, m/s^2
    tau_phi: float = 0.5  # roll time constant, s
    tau_theta: float = 0.5  # pitch time constant, s
    K_phi: float = 1.0  # roll gain
    K_theta: float = 1.0  # pitch gain
    damping: Vec3 = (0.1, 0.1, 0.2)  # (Ax, Ay, Az), 1/s


@dataclass(frozen=True)
class HorizonSpec(_Spec):
    """Prediction horizon: N steps of length ts (forward Euler)."""

    N: int = 30
    ts: float = 0.05


@dataclass(frozen=True)
class WeightsSpec(_Spec):
    """Diagonal cost weights; ``Qn`` is the terminal state weight (None: same as Qx)."""

    Qx: tuple[float, float, float, float, float, float, float, float] = (
        5.0,
        5.0,
        20.0,
        3.0,
        3.0,
        3.0,
        8.0,
        8.0,
    )
    Qu: Vec3 = (5.0, 10.0, 10.0)
    Qdu: Vec3 = (10.0, 25.0, 25.0)
    Qn: tuple[float, float, float, float, float, float, float, float] | None = None

    @property
    def terminal(self) -> tuple[float, ...]:
        """The terminal state weight actually used (Qn, or Qx when Qn is None)."""
        return self.Qx if self.Qn is None else self.Qn


@dataclass(frozen=True)
class InputsSpec(_Spec):
    """Input box u = (T, phi_ref, theta_ref), rate limits and input reference u_ref."""

    min: Vec3 = (5.0, -0.4, -0.4)
    max: Vec3 = (13.5, 0.4, 0.4)
    rate_max: tuple[float, float] = (0.07, 0.07)  # per step, for (phi_ref, theta_ref)
    reference: Vec3 | None = None  # u_ref; None means hover (g, 0, 0)

    def resolved_reference(self, g: float) -> Vec3:
        """u_ref: the given reference, or hover (g, 0, 0)."""
        return (float(g), 0.0, 0.0) if self.reference is None else self.reference


@dataclass(frozen=True)
class SeparationSpec(_Spec):
    """Agent-agent separation cylinder (radius r_safety, vertical half-height L)."""

    r_safety: float = 0.4
    half_height: float = 1.0
    margin: float = 0.0  # added to r_safety when planning, m
    vertical_margin: float = 0.0  # added to the half-height L when planning, m
    #: adaptive margins (codegen.symbolic.margins): the fraction of the vehicles' best-effort
    #: recovery a pair inside the planning cylinder plans with; None: fixed margins
    recovery: float | None = None
    #: adaptive margins: a pair whose set-points are closer than the full planning cylinder
    #: plans with this share of the clearance they leave (1: all of it, no slack)
    target_share: float = 1.0
    #: soft margins (docs/solver.md): the weight of the cost on the margin band (the planning
    #: cylinder minus the hard one); None: the margins are hard constraints
    soft_weight: float | None = None
    #: soft margins only: the share of both margins that stays a hard constraint
    hard_share: float = 0.4
    #: soft margins only: the depth (m) below which their cost is quadratic; linear beyond
    #: (a smoothed exact penalty)
    soft_smoothing: float = 0.01

    @property
    def planning_radius(self) -> float:
        """r_safety + margin: the radius the controller plans with."""
        return self.r_safety + self.margin

    @property
    def planning_half_height(self) -> float:
        """L + vertical_margin: the half-height the controller plans with (the back-off of the
        cylinder's vertical edge, where the product form of h is flat)."""
        return self.half_height + self.vertical_margin

    @property
    def hard_scale(self) -> float:
        """The share of both margins the hard separation constraint keeps: 1, or hard_share
        with soft margins (the band out to the planning cylinder is a cost)."""
        return 1.0 if self.soft_weight is None else self.hard_share

    @property
    def soft(self) -> bool:
        """Soft margins with a band that is not empty (a margin beyond the hard share)."""
        return (
            self.soft_weight is not None
            and self.hard_share < 1.0
            and (self.margin > 0 or self.vertical_margin > 0)
        )

    @property
    def soft_price(self) -> float:
        """The soft margins' price per metre of depth: soft_weight when :attr:`soft`, else 0
        (hard margins, or an empty band)."""
        return self.soft_weight if self.soft and self.soft_weight is not None else 0.0


@dataclass(frozen=True)
class ObstaclesSpec(_Spec):
    """Obstacle slots in p (capacity M, fixed at build time) and the planning margin."""

    capacity: int = 1
    margin: float = 0.0  # added to every active obstacle radius when planning, m

    def planning_radius(self, r: float) -> float:
        """r + margin for an active obstacle (r > 0); an inactive one (r = 0) stays 0."""
        return r + self.margin if r > 0 else 0.0


@dataclass(frozen=True)
class EstimatorSpec(_Spec):
    """The disturbance observer of docs/model.md ("Offset-free tracking"): a per-agent,
    per-axis Kalman filter on the one-step velocity residual that estimates the acceleration
    offset d_i sent in p's disturbance block. Its settings are compiled into the crate's
    `observer` kernel; `enabled` decides whether loops (the simulator, controllers) run it."""

    enabled: bool = False
    disturbance_std: float = 0.015  # random-walk std of d per step, m/s^2
    residual_std: float = 0.15  # std of the one-step acceleration residual, m/s^2
    initial_std: float = 1.0  # std of d before the first update, m/s^2
    limit: float = 3.0  # |d| per axis is clamped to this, m/s^2


#: With `solver.threads` unset, a solver uses 2 threads from this many agents (on a machine with
#: 2 cores or more), else 1: measured in docs/performance.md ("Threads").
AUTO_THREADS_MIN_AGENTS = 40


@dataclass(frozen=True)
class SolverSpec(_Spec):
    """Outer penalty (or ALM) loop around PANOC, and its limits."""

    method: str = "penalty"  # "penalty" | "alm"
    initial_penalty: float = 10.0
    penalty_update_factor: float = 10.0
    max_penalty: float | None = None  # cap on c; None: no cap
    max_outer_iterations: int = 4
    max_inner_iterations: int = 500
    # work budget per solve, gradient evaluations (docs/solver.md); None: none
    max_gradient_evaluations: int | None = None
    tolerance: float = 1e-4  # PANOC fixed-point residual
    initial_tolerance: float | None = None  # first inner problem; None: same as tolerance
    # PANOC also needs ||r||_inf / gamma below this to stop (docs/solver.md); None: off
    stationarity_tolerance: float | None = None
    # the same test for the inner problems at the penalty cap only; None: off
    cap_stationarity_tolerance: float | None = None
    infeasibility_tolerance: float = 1e-3  # on ||F||_inf
    lbfgs_memory: int = 10
    max_time_ms: float | None = 50.0  # per solve; None: no limit
    threads: int | None = None  # threads per solver; None: by size (2 from 40 agents, else 1)
    scaling: str = "none"  # "none" | "normalized"
    warm_start_duals: bool = False  # carry multipliers and penalty to the next solve
    # Declare a penalised term unreachable when a penalty increase shrank it by less than this
    # ratio (docs/solver.md); None: never (the paper's method).
    unreachable_ratio: float | None = None


@dataclass(frozen=True)
class ServerSpec(_Spec):
    """TCP server settings."""

    ip: str = "127.0.0.1"
    port: int = 8333
    # None: by size, room for the largest Run of the build (Layout.max_request_bytes)
    max_request_bytes: int | None = None
    read_timeout_ms: int = 5000
    token: str | None = None  # shared secret clients must send; None: none required


@dataclass(frozen=True)
class NoiseSpec(_Spec):
    """Standard deviations of the IID Gaussian plant noise added at every step."""

    position: float = 0.01  # m
    velocity: float = 0.005  # m/s
    attitude: float = 0.001  # rad


@dataclass(frozen=True)
class ReferenceChange(_Spec):
    """From time ``at`` (s) on, agent i's position reference is ``positions[i]``."""

    at: float
    positions: Positions


@dataclass(frozen=True)
class Cylinder(_Spec):
    """A vertical cylinder obstacle: centre (ox, oy, oz), radius r, height l."""

    center: Vec3
    radius: float
    height: float

    velocity: tuple[float, float] = (0.0, 0.0)  # horizontal (vx, vy), m/s; (0, 0): still
    motion: str = "constant"  # constant | random_turn (the true motion the plant flies)
    turn_rate: float = 0.5  # random_turn: std of the heading's random walk, rad / sqrt(s)

    def as_param(self) -> tuple[float, float, float, float, float]:
        """The 5 values of its slot in p: ox, oy, oz, r, l."""
        return (*self.center, self.radius, self.height)

    @property
    def moving(self) -> bool:
        """Whether the cylinder has a nonzero velocity."""
        return self.velocity != (0.0, 0.0)


@dataclass(frozen=True)
class TrajectorySpec(_Spec):
    """One agent's reference trajectory (``scenario.trajectories``): timed ``waypoints``
    (t, x, y, z), linearly interpolated and held after the last; or a ``circle`` or
    ``figure_eight`` about ``center`` of ``radius`` at ``speed`` from ``phase``
    (``direction`` 1: counter-clockwise, -1: clockwise). The circle's angle is
    phase + direction * speed / radius * t; the figure-eight (a lemniscate of Gerono) is
    (x, y) = center + radius (sin a, sin a cos a) with the same angle a."""

    kind: str  # waypoints | circle | figure_eight
    waypoints: tuple[tuple[float, float, float, float], ...] = ()
    center: Vec3 = (0.0, 0.0, 1.0)
    radius: float = 1.0
    speed: float = 1.0
    phase: float = 0.0  # rad
    direction: int = 1


@dataclass(frozen=True)
class EventSpec(_Spec):
    """A scenario event (``scenario.events``): at time ``t`` agent ``agent`` leaves the
    swarm, or joins it (again) at rest at ``position`` (None: where it left)."""

    t: float
    agent: int
    action: str  # leave | join
    position: Vec3 | None = None


Range = tuple[float, float]  # [min, max]


@dataclass(frozen=True)
class RandomFamilySpec(_Spec):
    """Knobs of the ``random:SEED`` family: random starts, targets and cylinders in an area."""

    x: Range = (-4.0, 4.0)  # area of starts, targets and cylinder centres, m
    y: Range = (-4.0, 4.0)
    altitude: Range = (0.5, 2.0)  # band of start and target altitudes, m
    cylinders: tuple[int, int] = (1, 3)  # count range, clipped to obstacles.capacity
    cylinder_radius: Range = (0.3, 0.8)  # m
    cylinder_height: Range = (4.0, 10.0)  # m, centred on the middle of the altitude band
    spacing: float = 1.0  # least horizontal distance between starts (and between targets), m
    clearance: float = 0.5  # least horizontal distance of a start/target from a cylinder, m
    duration: float | None = None  # s; None: 6 s + 1 s per metre of the longest leg


@dataclass(frozen=True)
class SwapFamilySpec(_Spec):
    """Knobs of the ``swap:SEED`` family: antipodal swaps across a circle on two levels."""

    radius: Range = (2.0, 3.0)  # circle radius range, m (raised to fit the spacing)
    altitude: Range = (0.5, 2.0)  # band the two flight levels are drawn from, m
    level_gap: float | None = None  # nominal dz between the levels, m; None: half_height
    level_jitter: float = 0.1  # the gap is drawn from level_gap +- this, m
    spacing: float = 1.0  # least horizontal distance between neighbours on the circle, m
    cylinders: tuple[int, int] = (0, 1)  # count range, clipped to obstacles.capacity
    cylinder_radius: Range = (0.2, 0.5)  # m
    cylinder_height: Range = (4.0, 10.0)  # m
    cylinder_offset: Range = (0.3, 0.6)  # axis distance from the centre / circle radius
    clearance: float = 0.5  # least horizontal distance of the centre, a start or a target
    duration: float | None = None  # s; None: 6 s + 1 s per metre of the diameter


@dataclass(frozen=True)
class IntruderFamilySpec(_Spec):
    """Knobs of the ``intruder:SEED`` family: the random family's starts and targets (its
    area, band, spacing and clearance) with moving cylinders crossing the agents' routes."""

    cylinders: tuple[int, int] = (1, 2)  # count range, clipped to obstacles.capacity
    cylinder_radius: Range = (0.3, 0.6)  # m
    cylinder_height: Range = (6.0, 10.0)  # m, centred on the middle of the random band
    speed: Range = (0.5, 1.5)  # m/s
    start_distance: float = 2.0  # least horizontal distance of a surface from a start at t=0, m
    motion: str = "constant"  # constant | random_turn (Cylinder.motion)
    turn_rate: float = 0.5  # random_turn: std of the heading's random walk, rad / sqrt(s)
    duration: float | None = None  # s; None: 6 s + 1 s per metre of the longest leg


@dataclass(frozen=True)
class TrackFamilySpec(_Spec):
    """Knobs of the ``track:SEED`` family: every agent on a circle or figure-eight, the paths
    crossing."""

    x: Range = (-1.5, 1.5)  # area of the trajectories' centres, m
    y: Range = (-1.5, 1.5)
    altitude: Range = (0.8, 1.6)  # band of the centres' altitudes, m
    radius: Range = (1.0, 2.0)  # m
    speed: Range = (0.5, 1.5)  # m/s
    figure_eight: float = 0.5  # share of figure-eights (the others are circles)
    spacing: float = 1.0  # least horizontal distance between two starts, m
    duration: float | None = None  # s; None: 2 s + the longest lap, at most 20 s + 2 s


@dataclass(frozen=True)
class GeneratorSpec(_Spec):
    """A scenario family and its layout seed (not the noise seed), with every family's knobs."""

    #: "random" | "swap" | "intruder" | "track"; None: knobs only (for --scenario FAMILY:SEED)
    family: str | None = None
    seed: int = 0  # layout seed
    random: RandomFamilySpec = field(default_factory=RandomFamilySpec)
    swap: SwapFamilySpec = field(default_factory=SwapFamilySpec)
    intruder: IntruderFamilySpec = field(default_factory=IntruderFamilySpec)
    track: TrackFamilySpec = field(default_factory=TrackFamilySpec)

    @property
    def name(self) -> str | None:
        """``family:seed`` (as ``--scenario`` takes it), or None without a family."""
        return None if self.family is None else f"{self.family}:{self.seed}"


@dataclass(frozen=True)
class WindSpec(_Spec):
    """A wind profile (world frame, m/s): ``constant`` = ``velocity``; ``sinusoid`` =
    ``velocity`` + amplitude * sin(2 pi frequency (t + phase)) per axis (gusts about a mean);
    ``ladder`` = rotorpy's LadderWind, ``steps`` levels from ``min`` to ``max``, each held
    ``duration`` seconds."""

    kind: str = "none"  # none | constant | sinusoid | ladder
    velocity: Vec3 = (0.0, 0.0, 0.0)  # mean wind, m/s (constant, sinusoid)
    amplitude: Vec3 = (0.0, 0.0, 0.0)  # gust amplitude per axis, m/s (sinusoid)
    frequency: Vec3 = (0.2, 0.2, 0.2)  # gust frequency per axis, Hz (sinusoid)
    phase: Vec3 = (0.0, 0.0, 0.0)  # gust phase offset per axis, s (sinusoid)
    min: Vec3 = (0.0, 0.0, 0.0)  # lowest level per axis, m/s (ladder)
    max: Vec3 = (1.0, 1.0, 0.0)  # highest level per axis, m/s (ladder)
    duration: Vec3 = (2.0, 2.0, 2.0)  # time each level is held, s (ladder)
    steps: tuple[int, int, int] = (5, 5, 1)  # levels per axis (ladder)


@dataclass(frozen=True)
class PlantSpec(_Spec):
    """What the closed loop flies (docs/plant.md): the prediction model or rotorpy's vehicle,
    the noise mode, the actuation delay and the wind."""

    name: str = "model"  # model | rotorpy
    vehicle: str = "hummingbird"  # hummingbird | crazyflie (rotorpy)
    noise_mode: str | None = None  # process | measurement | none; None: by plant
    delay: float = 0.0  # fixed actuation delay, s (< horizon.ts)
    delay_solve: bool = False  # also wait the measured solve time (round trip) per step
    inner_dt: float = 0.005  # rotorpy integration step inside a period, s
    integrator: str = "rk4"  # rk4 (fixed step) | rk45 (rotorpy's Multirotor.step, scipy)
    wind: WindSpec = field(default_factory=WindSpec)


@dataclass(frozen=True)
class ScenarioSpec(_Spec):
    """A closed-loop simulation: start, reference schedule, obstacles, noise.

    With ``generator.family`` set, start, references, obstacles and duration were generated
    by :mod:`codegen.spec.scenarios` (the loader does it); ``description`` says what they are.
    """

    duration: float  # s
    start: Positions  # agents start at rest (zero velocity and attitude)
    references: tuple[ReferenceChange, ...]  # sorted by ``at``; the first is at 0
    seed: int = 0
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    obstacles: tuple[Cylinder, ...] = ()  # at most obstacles.capacity
    outer_iterations: int | None = None  # overrides solver.max_outer_iterations in this run
    generator: GeneratorSpec | None = None  # the family that generated this scenario, if any
    description: str | None = None  # one line for logs and reports
    plant: PlantSpec = field(default_factory=PlantSpec)  # what the loop flies
    trajectories: tuple[TrajectorySpec, ...] = ()  # none, or one per agent
    events: tuple[EventSpec, ...] = ()  # sorted by t
    #: what the controller is sent of the obstacles' motion: their ``velocity``, or ``still``
    #: (zero velocities: to measure what the prediction buys)
    obstacle_prediction: str = "velocity"

    def num_steps(self, ts: float) -> int:
        """Number of controller steps in ``duration``."""
        return int(math.floor(self.duration / ts + 1e-9))

    def reference_at(self, t: float) -> Positions:
        """Position references in force at time t (changes apply from their ``at`` on)."""
        current = self.references[0].positions
        for change in self.references:
            if change.at <= t + 1e-9:
                current = change.positions
        return current


@dataclass(frozen=True)
class ReferenceSpec(_Spec):
    """What the cost tracks: ``setpoint`` (one x_ref per agent, the paper) or
    ``trajectory`` (a reference state for every stage j = 0..N of every agent, p's
    ``reference_trajectory`` block)."""

    kind: str = "setpoint"  # setpoint | trajectory

    @property
    def trajectory(self) -> bool:
        return self.kind == "trajectory"


@dataclass(frozen=True)
class ProblemSpec(_Spec):
    """A whole problem file, validated."""

    name: str
    agents: int = 4
    horizon: HorizonSpec = field(default_factory=HorizonSpec)
    model: ModelSpec = field(default_factory=ModelSpec)
    weights: WeightsSpec = field(default_factory=WeightsSpec)
    inputs: InputsSpec = field(default_factory=InputsSpec)
    separation: SeparationSpec = field(default_factory=SeparationSpec)
    obstacles: ObstaclesSpec = field(default_factory=ObstaclesSpec)
    solver: SolverSpec = field(default_factory=SolverSpec)
    estimator: EstimatorSpec = field(default_factory=EstimatorSpec)
    reference: ReferenceSpec = field(default_factory=ReferenceSpec)
    server: ServerSpec = field(default_factory=ServerSpec)
    scenario: ScenarioSpec | None = None

    @property
    def u_ref(self) -> Vec3:
        """The resolved input reference (hover (g, 0, 0) unless given)."""
        return self.inputs.resolved_reference(self.model.g)

    def canonical_json(self) -> str:
        """``to_dict()`` as compact JSON with sorted keys (stable input for a content hash)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)


def grid_positions(center: Vec3, spacing: float, columns: int | None, agents: int) -> Positions:
    """Agents in rows of `columns` (None: ceil(sqrt(agents))) in the horizontal plane at the
    height of `center`, `spacing` apart: agent k in row k // columns (rows stacked along -x)
    and column k % columns (along +y), the whole grid centred on `center`."""
    cols = columns if columns is not None else max(1, math.ceil(math.sqrt(agents)))
    rows = math.ceil(agents / cols)
    out = []
    for k in range(agents):
        r, c = divmod(k, cols)
        out.append(
            (
                float(center[0] - spacing * (r - (rows - 1) / 2)),
                float(center[1] + spacing * (c - (cols - 1) / 2)),
                float(center[2]),
            )
        )
    return tuple(out)


def line_positions(center: Vec3, axis: Vec3, spacing: float, agents: int) -> Positions:
    """p_i = center + axis * spacing * (i - (agents - 1) / 2), i = 0..agents-1."""
    out = []
    for i in range(agents):
        s = spacing * (i - (agents - 1) / 2)
        out.append(tuple(float(c + a * s) for c, a in zip(center, axis, strict=True)))
    return tuple(out)  # type: ignore[arg-type]
