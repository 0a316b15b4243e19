"""The key table (:data:`SCHEMA`): every problem-file key, its value type and its meaning.

Defaults are not repeated here: they are read from the dataclasses in
:mod:`codegen.spec.models` (:func:`field_default`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from codegen.runtime.client.protocol import MAX_REQUEST_BYTES_LIMIT
from codegen.spec import scenarios as _families
from codegen.spec.loader.values import (
    POINT,
    Bool,
    Choice,
    Float,
    Int,
    IPAddress,
    Nullable,
    PositionsType,
    Seq,
    Str,
    ValueType,
    Vec,
)
from codegen.spec.models import (
    AUTO_THREADS_MIN_AGENTS,
    Cylinder,
    EstimatorSpec,
    EventSpec,
    GeneratorSpec,
    HorizonSpec,
    InputsSpec,
    IntruderFamilySpec,
    ModelSpec,
    NoiseSpec,
    ObstaclesSpec,
    PlantSpec,
    ProblemSpec,
    RandomFamilySpec,
    ReferenceChange,
    ReferenceSpec,
    ScenarioSpec,
    SeparationSpec,
    ServerSpec,
    SolverSpec,
    SwapFamilySpec,
    TrackFamilySpec,
    TrajectorySpec,
    WeightsSpec,
    WindSpec,
)

NAME_PATTERN = r"[A-Za-z][A-Za-z0-9_]*"


@dataclass(frozen=True)
class Leaf:
    """A key holding a value of ``type``; its default comes from the dataclass field."""

    type: ValueType
    doc: str


@dataclass(frozen=True)
class Section:
    """A mapping of keys that becomes dataclass ``cls``."""

    cls: type
    doc: str


@dataclass(frozen=True)
class Items:
    """A list of mappings, each becoming dataclass ``cls``; item keys are ``path[].key``."""

    cls: type
    doc: str
    min_items: int = 0


F_POS, F_NONNEG = Float(gt=0), Float(ge=0)
_POSITIONS = PositionsType()
_RANGE, _BAND, _SIZES = Vec(2, Float()), Vec(2, F_NONNEG), Vec(2, F_POS)  # [min, max]
_COUNTS, _FRACTIONS = Vec(2, Int(ge=0)), Vec(2, Float(ge=0, le=1))

#: The one table: key path -> entry, in dataclass field order.
SCHEMA: dict[str, Leaf | Section | Items] = {
    "name": Leaf(Str(NAME_PATTERN), "Problem name; names the generated crate and artefacts."),
    "agents": Leaf(Int(ge=1), "Number of agents Na."),
    "horizon": Section(HorizonSpec, "Prediction horizon."),
    "horizon.N": Leaf(Int(ge=1), "Prediction steps (horizon length N * ts seconds)."),
    "horizon.ts": Leaf(F_POS, "Sampling time (forward Euler step and controller period), s."),
    "model": Section(ModelSpec, "MAV model, the same for every agent."),
    "model.g": Leaf(F_POS, "Gravitational acceleration, m/s^2."),
    "model.tau_phi": Leaf(F_POS, "Roll time constant, s."),
    "model.tau_theta": Leaf(F_POS, "Pitch time constant, s."),
    "model.K_phi": Leaf(F_POS, "Roll gain."),
    "model.K_theta": Leaf(F_POS, "Pitch gain."),
    "model.damping": Leaf(Vec(3, F_NONNEG), "Linear drag [Ax, Ay, Az], 1/s."),
    "weights": Section(
        WeightsSpec,
        "Diagonal cost weights. State order [px, py, pz, vx, vy, vz,"
        " phi, theta]; input order [T, phi_ref, theta_ref].",
    ),
    "weights.Qx": Leaf(Vec(8, F_NONNEG), "State tracking weight, stages j = 0..N-1."),
    "weights.Qu": Leaf(Vec(3, F_NONNEG), "Input tracking weight (towards inputs.reference)."),
    "weights.Qdu": Leaf(Vec(3, F_NONNEG), "Input change weight on u_j - u_{j-1}."),
    "weights.Qn": Leaf(
        Nullable(Vec(8, F_NONNEG)), "Terminal state weight (j = N); null: same as Qx."
    ),
    "inputs": Section(InputsSpec, "Input box (hard, by projection) and rate limits (penalised)."),
    "inputs.min": Leaf(
        Vec(3, Float()),
        "Lower input bounds [T (m/s^2), phi_ref (rad), theta_ref (rad)]; each below inputs.max.",
    ),
    "inputs.max": Leaf(Vec(3, Float()), "Upper input bounds."),
    "inputs.rate_max": Leaf(Vec(2, F_POS), "Largest change per step of [phi_ref, theta_ref], rad."),
    "inputs.reference": Leaf(
        Nullable(Vec(3, Float())), "Input reference u_ref; null: hover [model.g, 0, 0]."
    ),
    "separation": Section(SeparationSpec, "Agent-agent separation cylinder."),
    "separation.r_safety": Leaf(F_POS, "Horizontal safety distance between agents, m."),
    "separation.half_height": Leaf(F_POS, "Vertical half-height L of the separation cylinder, m."),
    "separation.margin": Leaf(F_NONNEG, "Back-off added to r_safety when planning, m."),
    "separation.vertical_margin": Leaf(
        F_NONNEG,
        "Back-off added to the half-height L when planning (the cylinder's vertical edge), m.",
    ),
    "separation.recovery": Leaf(
        Nullable(Float(gt=0)),
        "Adaptive margins (opt-in; docs/solver.md): a pair that noise pushed inside the"
        " planning cylinder plans to win the margins back at this fraction of the vehicles'"
        " best effort (never asked to beat its coast over the first states), and a pair whose"
        " set-points lie inside the margins plans with at most the clearance they leave"
        " (separation.target_share of it); null: fixed margins.",
    ),
    "separation.target_share": Leaf(
        Float(gt=0, le=1),
        "Adaptive margins only: a pair whose set-points are closer than r_safety + margin plans"
        " with this share of their clearance as its margin; below 1 the rest is slack at the"
        " set-points (better tracking, less protection against noise).",
    ),
    "separation.soft_weight": Leaf(
        Nullable(F_POS),
        "Soft margins (docs/solver.md): only separation.hard_share of both margins is a hard"
        " constraint; a pair inside the rest of the planning cylinder costs soft_weight per"
        " metre of depth (smoothed below separation.soft_smoothing) at every predicted state:"
        " an exact penalty, so the plan keeps the margins whenever it can, and where the noise"
        " makes them unreachable the solve still converges. Opt-in: PANOC can stop early at"
        " the price's steep corner (a stale plan). null: hard margins.",
    ),
    "separation.hard_share": Leaf(
        Float(ge=0, le=1),
        "Soft margins only: the share of separation.margin and separation.vertical_margin"
        " that stays a hard constraint (0: the hard cylinder is the true one).",
    ),
    "separation.soft_smoothing": Leaf(
        F_POS,
        "Soft margins only: below this depth (m) their cost is soft_weight * depth^2 /"
        " (2 soft_smoothing), beyond it soft_weight * (depth - soft_smoothing / 2).",
    ),
    "obstacles": Section(ObstaclesSpec, "Cylinder obstacles (run-time parameters)."),
    "obstacles.capacity": Leaf(
        Int(ge=0), "Obstacle slots M in p (fixed at build time); an unused slot has r = 0."
    ),
    "obstacles.margin": Leaf(F_NONNEG, "Added to every active obstacle radius when planning, m."),
    "solver": Section(SolverSpec, "Outer loop around PANOC and its limits."),
    "solver.method": Leaf(
        Choice("penalty", "alm"),
        "`penalty`: the paper's quadratic penalty method; `alm`: augmented Lagrangian.",
    ),
    "solver.initial_penalty": Leaf(F_POS, "Penalty c of the first outer iteration."),
    "solver.penalty_update_factor": Leaf(
        Float(gt=1), "c is multiplied by this after each outer iteration."
    ),
    "solver.max_penalty": Leaf(
        Nullable(F_POS),
        "Largest penalty c; null: no cap (the paper). "
        "Keeps inner problems well conditioned when a "
        "constraint cannot be met.",
    ),
    "solver.max_outer_iterations": Leaf(
        Int(ge=1), "Outer iterations (the paper: 4; 5 for the crossing)."
    ),
    "solver.max_inner_iterations": Leaf(Int(ge=1), "PANOC iterations per inner problem."),
    "solver.max_gradient_evaluations": Leaf(
        Nullable(Int(ge=1)),
        "Work budget per solve in gradient evaluations (a deterministic bound, unlike "
        "max_time_ms); null: none.",
    ),
    "solver.tolerance": Leaf(F_POS, "PANOC tolerance on the fixed-point residual."),
    "solver.initial_tolerance": Leaf(
        Nullable(F_POS), "Tolerance of the first inner problem; null: solver.tolerance."
    ),
    "solver.stationarity_tolerance": Leaf(
        Nullable(F_POS),
        "PANOC also needs ||r||_inf / gamma (the projected gradient) below this to stop; "
        "null: ||r||_inf alone (OpEn's test).",
    ),
    "solver.cap_stationarity_tolerance": Leaf(
        Nullable(F_POS),
        "The same test for the inner problems at the penalty cap (c = max_penalty) only; "
        "null: off.",
    ),
    "solver.infeasibility_tolerance": Leaf(
        F_POS,
        "Outer loop stops when ||F(z)||_inf is below this. A planning constraint is met when "
        "its depth, in metres inside a cylinder or radians of rate excess, is at most this "
        "value; the solver reports Infeasible when it establishes that no plan gets every "
        "term within it.",
    ),
    "solver.lbfgs_memory": Leaf(Int(ge=1), "L-BFGS memory."),
    "solver.max_time_ms": Leaf(
        Nullable(F_POS), "Time limit per solve, ms; null: no limit (benchmarks)."
    ),
    "solver.threads": Leaf(
        Nullable(Int(ge=1, le=64)),
        "Threads per solver (the build's default; servers, the C ABI and the in-process "
        "binding can override it); null: 2 from "
        f"{AUTO_THREADS_MIN_AGENTS} agents if the machine has 2 cores, else 1. "
        "Results are bit-identical for any number.",
    ),
    "solver.scaling": Leaf(
        Choice("none", "normalized"),
        "`normalized`: scale the constraint families alike (same sets).",
    ),
    "solver.warm_start_duals": Leaf(
        Bool(), "Start each solve from the previous solve's multipliers (shifted) and penalty."
    ),
    "solver.unreachable_ratio": Leaf(
        Nullable(Float(gt=0, lt=1)),
        "A term still violated after a penalty increase shrank it "
        "by less than this ratio is unreachable (e.g. fixed by x0): "
        "it stays penalised but stops counting for convergence; "
        "null: never (the paper).",
    ),
    "estimator": Section(
        EstimatorSpec,
        "Disturbance observer for offset-free tracking (d in p's disturbance block).",
    ),
    "estimator.enabled": Leaf(
        Bool(), "Run the observer in closed loops and send its estimate; false: send d = 0."
    ),
    "estimator.disturbance_std": Leaf(
        F_POS, "Random-walk std of the acceleration offset d per step, m/s^2 (speed of the filter)."
    ),
    "estimator.residual_std": Leaf(
        F_POS, "Std of the one-step acceleration residual (measurement noise / Ts), m/s^2."
    ),
    "estimator.initial_std": Leaf(F_POS, "Std of d before the first update, m/s^2."),
    "estimator.limit": Leaf(F_POS, "Clamp of |d| per axis, m/s^2."),
    "reference": Section(ReferenceSpec, "What the cost tracks (docs/model.md)."),
    "reference.kind": Leaf(
        Choice("setpoint", "trajectory"),
        "`setpoint`: one reference state x_ref per agent (the paper); `trajectory`: a"
        " reference state for every stage j = 0..N of every agent (p's"
        " `reference_trajectory` block, sent every step).",
    ),
    "server": Section(ServerSpec, "TCP server of the generated crate."),
    "server.ip": Leaf(IPAddress(), "Address to bind."),
    "server.port": Leaf(Int(ge=1, le=65535), "TCP port."),
    "server.max_request_bytes": Leaf(
        Nullable(Int(ge=1, le=MAX_REQUEST_BYTES_LIMIT)),
        "Largest accepted request, bytes; null: by size, room for a Run carrying p, an initial "
        "guess and initial multipliers at full precision (26 bytes a number), at least 1 MiB.",
    ),
    "server.read_timeout_ms": Leaf(Int(ge=1), "Read timeout per request, ms."),
    "server.token": Leaf(Nullable(Str()), "Shared secret clients must send; null: none."),
    "scenario": Section(ScenarioSpec, "Closed-loop simulation; null or absent: none."),
    "scenario.duration": Leaf(F_POS, "Simulated time, s."),
    "scenario.start": Leaf(_POSITIONS, "Start positions; agents start at rest, level."),
    "scenario.references": Items(
        ReferenceChange, "Position reference schedule, sorted by `at`, the first at 0.", min_items=1
    ),
    "scenario.references[].at": Leaf(F_NONNEG, "Time from which this reference applies, s."),
    "scenario.references[].positions": Leaf(
        _POSITIONS, "Reference position of every agent (zero velocity and attitude)."
    ),
    "scenario.seed": Leaf(Int(ge=0), "Seed of the plant noise."),
    "scenario.noise": Section(NoiseSpec, "Standard deviations of the Gaussian plant noise."),
    "scenario.noise.position": Leaf(F_NONNEG, "Position noise, m."),
    "scenario.noise.velocity": Leaf(F_NONNEG, "Velocity noise, m/s."),
    "scenario.noise.attitude": Leaf(F_NONNEG, "Roll and pitch noise, rad."),
    "scenario.obstacles": Items(
        Cylinder, "Cylinders present in the run (at most obstacles.capacity)."
    ),
    "scenario.obstacles[].center": Leaf(POINT, "Centre [ox, oy, oz], m."),
    "scenario.obstacles[].radius": Leaf(F_POS, "Radius r, m."),
    "scenario.obstacles[].height": Leaf(F_POS, "Height l, m (extends l/2 above and below oz)."),
    "scenario.obstacles[].velocity": Leaf(
        Vec(2, Float()), "Horizontal velocity [vx, vy], m/s; [0, 0]: still."
    ),
    "scenario.obstacles[].motion": Leaf(
        Choice("constant", "random_turn"),
        "How the cylinder truly moves: `constant` velocity, or `random_turn` (its speed kept,"
        " its heading a seeded random walk) so that the truth differs from the"
        " constant-velocity prediction.",
    ),
    "scenario.obstacles[].turn_rate": Leaf(
        F_NONNEG, "random_turn: std of the heading's random walk, rad per sqrt(s)."
    ),
    "scenario.outer_iterations": Leaf(
        Nullable(Int(ge=1)), "Overrides solver.max_outer_iterations in this run; null: no."
    ),
    "scenario.generator": Section(
        GeneratorSpec,
        "A scenario family that generates `start`, "
        "`references`, `obstacles` and `duration` "
        "(docs/simulation.md#scenario-families); null or absent: none.",
    ),
    "scenario.generator.family": Leaf(
        Nullable(Choice(*_families.FAMILIES)),
        "`random`, `swap`, `intruder` or `track`: generate the scenario (then leave "
        "start, references, obstacles, duration and, for `track`, trajectories out); null: "
        "the knobs below only serve `--scenario FAMILY:SEED`.",
    ),
    "scenario.generator.seed": Leaf(
        Int(ge=0), "Layout seed: picks the layout only (the noise has `scenario.seed`)."
    ),
    "scenario.generator.random": Section(
        RandomFamilySpec, "Knobs of `random:SEED`: random starts, targets and cylinders in an area."
    ),
    "scenario.generator.random.x": Leaf(
        _RANGE, "x range [min, max] of starts, targets and cylinder centres, m."
    ),
    "scenario.generator.random.y": Leaf(_RANGE, "y range [min, max], m."),
    "scenario.generator.random.altitude": Leaf(
        _BAND, "Altitude band [min, max] of starts and targets, m."
    ),
    "scenario.generator.random.cylinders": Leaf(
        _COUNTS, "Number of cylinders [min, max], clipped to obstacles.capacity."
    ),
    "scenario.generator.random.cylinder_radius": Leaf(_SIZES, "Cylinder radius range, m."),
    "scenario.generator.random.cylinder_height": Leaf(
        _SIZES, "Cylinder height range, m; centred on the middle of the band."
    ),
    "scenario.generator.random.spacing": Leaf(
        F_POS,
        "Least horizontal distance between two "
        "starts, and between two targets (at least "
        "the separation planning radius); also "
        "between cylinder surfaces, m.",
    ),
    "scenario.generator.random.clearance": Leaf(
        F_NONNEG,
        "Least horizontal distance of a "
        "start or target from a cylinder "
        "surface (at least obstacles.margin), "
        "m.",
    ),
    "scenario.generator.random.duration": Leaf(
        Nullable(F_POS),
        "Simulated time, s; null: 6 s + 1 s per metre of the longest start-target leg.",
    ),
    "scenario.generator.swap": Section(
        SwapFamilySpec,
        "Knobs of `swap:SEED`: antipodal swaps "
        "through the centre of a circle on two flight levels.",
    ),
    "scenario.generator.swap.radius": Leaf(
        _SIZES, "Circle radius range, m; its min is raised to fit the agents `spacing` apart."
    ),
    "scenario.generator.swap.altitude": Leaf(
        _BAND, "Band [min, max] both flight levels lie in, m."
    ),
    "scenario.generator.swap.level_gap": Leaf(
        Nullable(F_NONNEG),
        "Nominal height between the two levels, m; null: separation.half_height.",
    ),
    "scenario.generator.swap.level_jitter": Leaf(
        F_NONNEG, "The gap is drawn uniformly from level_gap +- this, m."
    ),
    "scenario.generator.swap.spacing": Leaf(
        F_POS,
        "Least horizontal distance between "
        "neighbours on the circle (at least the "
        "separation planning radius), m.",
    ),
    "scenario.generator.swap.cylinders": Leaf(
        _COUNTS, "Number of cylinders [min, max], clipped to obstacles.capacity."
    ),
    "scenario.generator.swap.cylinder_radius": Leaf(_SIZES, "Cylinder radius range, m."),
    "scenario.generator.swap.cylinder_height": Leaf(_SIZES, "Cylinder height range, m."),
    "scenario.generator.swap.cylinder_offset": Leaf(
        _FRACTIONS,
        "Distance of a cylinder axis from the centre, as a fraction of the circle radius.",
    ),
    "scenario.generator.swap.clearance": Leaf(
        F_NONNEG,
        "Least horizontal distance of the "
        "centre, every start and every target "
        "from a cylinder surface (at least "
        "obstacles.margin), m.",
    ),
    "scenario.generator.swap.duration": Leaf(
        Nullable(F_POS), "Simulated time, s; null: 6 s + 1 s per metre of the diameter."
    ),
    "scenario.generator.intruder": Section(
        IntruderFamilySpec,
        "Knobs of `intruder:SEED`: the starts and targets of `random` (its x, y, altitude,"
        " spacing and clearance) with moving cylinders crossing the agents' routes.",
    ),
    "scenario.generator.intruder.cylinders": Leaf(
        _COUNTS, "Number of moving cylinders [min, max], clipped to obstacles.capacity."
    ),
    "scenario.generator.intruder.cylinder_radius": Leaf(_SIZES, "Cylinder radius range, m."),
    "scenario.generator.intruder.cylinder_height": Leaf(
        _SIZES, "Cylinder height range, m; centred on the middle of the random band."
    ),
    "scenario.generator.intruder.speed": Leaf(
        _SIZES, "Cylinder speed range [min, max], m/s (constant velocity across a route)."
    ),
    "scenario.generator.intruder.start_distance": Leaf(
        F_NONNEG,
        "Least horizontal distance of every cylinder surface from every start at t = 0, m.",
    ),
    "scenario.generator.intruder.motion": Leaf(
        Choice("constant", "random_turn"),
        "The cylinders' true motion (scenario.obstacles[].motion): `constant` velocity, or"
        " `random_turn` (heading a seeded random walk).",
    ),
    "scenario.generator.intruder.turn_rate": Leaf(
        F_NONNEG, "random_turn: std of the heading's random walk, rad per sqrt(s)."
    ),
    "scenario.generator.intruder.duration": Leaf(
        Nullable(F_POS),
        "Simulated time, s; null: 6 s + 1 s per metre of the longest start-target leg.",
    ),
    "scenario.generator.track": Section(
        TrackFamilySpec,
        "Knobs of `track:SEED`: every agent on a circle or figure-eight trajectory, the"
        " paths crossing.",
    ),
    "scenario.generator.track.x": Leaf(_RANGE, "x range [min, max] of the paths' centres, m."),
    "scenario.generator.track.y": Leaf(_RANGE, "y range [min, max] of the paths' centres, m."),
    "scenario.generator.track.altitude": Leaf(
        _BAND, "Altitude band [min, max] of the paths (each flown level), m."
    ),
    "scenario.generator.track.radius": Leaf(_SIZES, "Path radius range, m."),
    "scenario.generator.track.speed": Leaf(
        _SIZES, "Speed range along the path, m/s (figure-eight: radius times angular rate)."
    ),
    "scenario.generator.track.figure_eight": Leaf(
        Float(ge=0, le=1), "Share of figure-eights (drawn per agent; the others are circles)."
    ),
    "scenario.generator.track.spacing": Leaf(
        F_POS,
        "Least horizontal distance between two starts (the trajectories' t = 0 points; at"
        " least the separation planning radius), m.",
    ),
    "scenario.generator.track.duration": Leaf(
        Nullable(F_POS), "Simulated time, s; null: 2 s + the longest lap, at most 22 s."
    ),
    "scenario.description": Leaf(
        Nullable(Str()), "One line for logs and reports; null: none, or the generator's."
    ),
    "scenario.plant": Section(
        PlantSpec, "What the loop flies (docs/plant.md): plant, noise mode, delay, wind."
    ),
    "scenario.plant.name": Leaf(
        Choice("model", "rotorpy"),
        "`model`: the prediction model (forward Euler); `rotorpy`: rotorpy's quadrotor "
        "(optional extra `cnmpc-gen[rotorpy]`).",
    ),
    "scenario.plant.vehicle": Leaf(
        Choice("hummingbird", "crazyflie"), "rotorpy vehicle (ignored by the model plant)."
    ),
    "scenario.plant.noise_mode": Leaf(
        Nullable(Choice("process", "measurement", "none")),
        "`process`: scenario.noise added to the state every step; `measurement`: added to "
        "what the controller sees only; null: process on the model, measurement on rotorpy.",
    ),
    "scenario.plant.delay": Leaf(
        F_NONNEG, "Actuation delay, s (< horizon.ts): the previous input holds this long."
    ),
    "scenario.plant.delay_solve": Leaf(
        Bool(), "Add each step's measured solve time (round trip) to the delay."
    ),
    "scenario.plant.inner_dt": Leaf(
        Float(gt=0, le=0.01), "rotorpy integration step inside each period, s."
    ),
    "scenario.plant.integrator": Leaf(
        Choice("rk4", "rk45"),
        "rotorpy integrator per inner step: `rk4` (fixed step, fast) or `rk45` "
        "(rotorpy's own Multirotor.step, scipy's adaptive RK45).",
    ),
    "scenario.plant.wind": Section(WindSpec, "Wind profile, world frame (rotorpy and model)."),
    "scenario.plant.wind.kind": Leaf(
        Choice("none", "constant", "sinusoid", "ladder"),
        "`constant`: velocity; `sinusoid`: velocity + amplitude sin(2 pi frequency "
        "(t + phase)); `ladder`: steps levels from min to max, each held duration s.",
    ),
    "scenario.plant.wind.velocity": Leaf(POINT, "Mean wind [wx, wy, wz], m/s."),
    "scenario.plant.wind.amplitude": Leaf(Vec(3, F_NONNEG), "Gust amplitude per axis, m/s."),
    "scenario.plant.wind.frequency": Leaf(Vec(3, F_NONNEG), "Gust frequency per axis, Hz."),
    "scenario.plant.wind.phase": Leaf(POINT, "Gust phase offset per axis, s."),
    "scenario.plant.wind.min": Leaf(POINT, "Ladder: lowest level per axis, m/s."),
    "scenario.plant.wind.max": Leaf(POINT, "Ladder: highest level per axis (>= min), m/s."),
    "scenario.plant.wind.duration": Leaf(Vec(3, F_POS), "Ladder: time a level is held, s."),
    "scenario.plant.wind.steps": Leaf(Vec(3, Int(ge=1)), "Ladder: number of levels per axis."),
    "scenario.trajectories": Items(
        TrajectorySpec,
        "Reference trajectories, one per agent in agent order (empty: `references` alone)."
        " Each step the loop sends the window [t, t + N ts]: a trajectory build tracks it"
        " stage by stage, a setpoint build is sent its first point as x_ref.",
    ),
    "scenario.trajectories[].kind": Leaf(
        Choice("waypoints", "circle", "figure_eight"),
        "`waypoints`: timed points, linearly interpolated, held after the last; `circle`,"
        " `figure_eight` (a lemniscate of Gerono): generators about `center`.",
    ),
    "scenario.trajectories[].waypoints": Leaf(
        Seq(Vec(4, Float())),
        "waypoints: [t, x, y, z] rows, t increasing from 0, s and m.",
    ),
    "scenario.trajectories[].center": Leaf(POINT, "circle, figure_eight: centre, m."),
    "scenario.trajectories[].radius": Leaf(F_POS, "circle, figure_eight: radius, m."),
    "scenario.trajectories[].speed": Leaf(
        F_NONNEG, "circle: speed, m/s; figure_eight: radius times its angular rate, m/s."
    ),
    "scenario.trajectories[].phase": Leaf(Float(), "Angle at t = 0, rad."),
    "scenario.trajectories[].direction": Leaf(
        Int(ge=-1, le=1), "1: counter-clockwise, -1: clockwise."
    ),
    "scenario.events": Items(
        EventSpec, "Agents that leave and join the swarm during the flight, in time order."
    ),
    "scenario.events[].t": Leaf(F_NONNEG, "Time of the event, s."),
    "scenario.events[].agent": Leaf(Int(ge=0), "The agent (0-based, < agents)."),
    "scenario.events[].action": Leaf(Choice("leave", "join"), "`leave` or `join`."),
    "scenario.events[].position": Leaf(
        Nullable(POINT), "join: where the agent appears at rest; null: where it left."
    ),
    "scenario.obstacle_prediction": Leaf(
        Choice("velocity", "still"),
        "What the controller is sent of the obstacles' motion: `velocity` (their true"
        " velocity at each step, predicted constant over the horizon) or `still` (zero"
        " velocities: they are predicted standing, to measure what the prediction buys).",
    ),
}


def parent(path: str) -> str:
    head, _, _ = path.rpartition(".")
    return head


def last(path: str) -> str:
    return path.rpartition(".")[2]


def _children_table() -> dict[str, dict[str, tuple[str, Leaf | Section | Items]]]:
    table: dict[str, dict[str, tuple[str, Leaf | Section | Items]]] = {"": {}}
    for path, entry in SCHEMA.items():
        if isinstance(entry, Section):
            table[path] = {}
        elif isinstance(entry, Items):
            table[path + "[]"] = {}
        table[parent(path)][last(path)] = (path, entry)
    return table


CHILDREN = _children_table()


def section_class(schema_path: str) -> type:
    if schema_path == "":
        return ProblemSpec
    entry = SCHEMA[schema_path.removesuffix("[]")]
    assert isinstance(entry, (Section, Items))
    return entry.cls


def field_default(cls: type, name: str) -> Any:
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
    return dataclasses.MISSING
