"""What the closed loop flies: the plant seam between the solver's input and the next state.

A :class:`Plant` holds the true state of every agent. Each control period the loop applies
the solver's input with :meth:`Plant.step` (the true state after one Ts) and hands the
controller :meth:`Plant.measured` (what the sensors report). Keeping the two apart is what
lets an estimator sit between the measurement and the solver later, and lets every safety
and tracking figure be computed on the true state.

Two plants (docs/plant.md):

- :class:`ModelPlant`: the prediction model itself (forward Euler,
  :func:`codegen.symbolic.dynamics.euler_np`); with ``noise="process"`` exactly docs/model.md's
  plant (noise added to the state every step, the measurement is the state).
- :class:`RotorpyPlant`: rotorpy's ``Multirotor`` (rigid body, rotor dynamics and drag, wind),
  one per agent, commanded through ``cmd_ctatt``; an optional extra (``pip install
  'cnmpc-gen[rotorpy]'``).

Noise modes: ``process`` (N(0, std^2) added to the true state after every step),
``measurement`` (added to what the controller sees only) and ``none``. Actuation delay: the
previous input stays applied for the first ``delay`` seconds of a period.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from codegen.errors import PlantUnavailable
from codegen.spec.layout import NU, NX
from codegen.spec.models import ModelSpec, PlantSpec, ProblemSpec, WindSpec
from codegen.symbolic.dynamics import euler_np

NOISE_MODES = ("process", "measurement", "none")
VEHICLES = ("hummingbird", "crazyflie")
PLANTS = ("model", "rotorpy")
INTEGRATORS = ("rk4", "rk45")  # rk45: rotorpy's own Multirotor.step (scipy solve_ivp)
INSTALL_HINT = (
    "the rotorpy plant needs the optional extra: pip install 'cnmpc-gen[rotorpy]' "
    "(or pip install --no-deps rotorpy==3.0.0 scipy; torch is not needed)"
)
#: a wind profile: world-frame wind velocity (3,) at time t, m/s
Wind = Callable[[float], np.ndarray]


@runtime_checkable
class Plant(Protocol):
    """The plant seam of :func:`codegen.sim.loop.simulate`."""

    name: str

    def reset(self, x0: np.ndarray) -> None:
        """Start every agent from state ``x0`` (Na, 8), at time 0."""

    def step(self, u: np.ndarray, ts: float, delay: float = 0.0) -> np.ndarray:
        """Apply ``u`` (Na, 3) for one period ``ts`` (the previous input for the first
        ``delay`` seconds); the true state (Na, 8) at the end of the period."""

    def measured(self, rng: np.random.Generator) -> np.ndarray:
        """What the controller sees of the current true state (Na, 8)."""

    def place(self, agent: int, x: np.ndarray) -> None:
        """Put one agent in state ``x`` (8,) now (an agent joining the swarm, or held where
        it left: docs/simulation.md, "Events"); the others are untouched."""

    def set_active(self, active: np.ndarray) -> None:
        """The agents in the swarm (Na bools): only they draw noise, in slot order, so a
        crate built for more agents flying a subset meets the noise a build of that subset
        meets with the same seed (docs/simulation.md, "Events")."""

    def describe(self) -> dict[str, Any]:
        """Everything a replay needs to rebuild this plant (JSON-ready), for the log."""


def swarm_noise(
    rng: np.random.Generator, shape: tuple[int, ...], std: np.ndarray, active: np.ndarray | None
) -> np.ndarray:
    """Gaussian noise of `shape` (Na, 8) with per-state `std`, drawn for the agents in the
    swarm only, in slot order (rows of agents out are 0). With every agent in it (or None)
    it is exactly ``rng.standard_normal(shape) * std``."""
    if active is None or bool(np.all(active)):
        return rng.standard_normal(shape) * std
    w = np.zeros(shape)
    w[active] = rng.standard_normal((int(np.count_nonzero(active)), *shape[1:])) * std
    return w


def noise_vector(spec: ProblemSpec) -> np.ndarray:
    """Per-state standard deviation (8,) of the scenario's noise (``scenario.noise``)."""
    if spec.scenario is None:
        raise ValueError(f"problem {spec.name!r} has no scenario (no plant noise to draw)")
    n = spec.scenario.noise
    return np.array([n.position] * 3 + [n.velocity] * 3 + [n.attitude] * 2, dtype=float)


# --------------------------------------------------------------------------- wind


def wind_profile(w: WindSpec) -> Wind:
    """The world-frame wind of ``w`` as a function of time, built from rotorpy's
    ``default_winds`` when rotorpy is installed (the same formulas otherwise, so that the
    model plant does not need it)."""
    mean = np.asarray(w.velocity, float)
    if w.kind == "none":
        return lambda t: np.zeros(3)
    if w.kind == "constant":
        return lambda t: mean.copy()
    if w.kind == "sinusoid":
        amp, freq, ph = (np.asarray(v, float) for v in (w.amplitude, w.frequency, w.phase))
        return lambda t: mean + amp * np.sin(2 * np.pi * freq * (t + ph))
    if w.kind == "ladder":
        lo, hi = np.asarray(w.min, float), np.asarray(w.max, float)
        dur, n = np.asarray(w.duration, float), np.asarray(w.steps, int)
        levels = [np.linspace(lo[i], hi[i], n[i]) for i in range(3)]

        def ladder(t: float) -> np.ndarray:  # rotorpy's LadderWind, stateless (start at min)
            idx = [int(math.floor(t / dur[i] + 1e-9)) % n[i] for i in range(3)]
            return np.array([levels[i][idx[i]] for i in range(3)])

        return ladder
    raise ValueError(f"unknown wind kind {w.kind!r} (one of none, constant, sinusoid, ladder)")


# --------------------------------------------------------------------------- the model plant


def _euler_wind(x: np.ndarray, u: np.ndarray, m: ModelSpec, dt: float, wind: np.ndarray):
    """One Euler step of the prediction model with the drag acting on the airspeed v - wind
    (no wind: exactly :func:`codegen.symbolic.dynamics.euler_np`)."""
    x1 = euler_np(x, u, m, dt)
    if np.any(wind):
        x1[:, 3:6] += dt * np.asarray(m.damping, float) * wind
    return x1


class ModelPlant:
    """The prediction model as the plant. ``noise="process"`` is docs/model.md's plant:
    x(k+1) = Euler(x(k), u(k)) + w(k), w ~ N(0, diag(std^2)) drawn from ``rng``."""

    name = "model"

    def __init__(
        self,
        model: ModelSpec,
        std: np.ndarray,
        rng: np.random.Generator,
        noise: str = "process",
        wind: WindSpec | None = None,
        spec: PlantSpec | None = None,
    ):
        if noise not in NOISE_MODES:
            raise ValueError(f"noise mode must be one of {', '.join(NOISE_MODES)}, got {noise!r}")
        self.model, self.std, self.rng, self.noise = model, np.asarray(std, float), rng, noise
        self.wind_spec = wind or WindSpec()
        self.wind = wind_profile(self.wind_spec)
        self.spec = spec
        self.x = np.zeros((0, NX))
        self.u_prev: np.ndarray | None = None
        self.t = 0.0
        self.active: np.ndarray | None = None

    def reset(self, x0: np.ndarray) -> None:
        self.x = np.array(x0, float)
        self.u_prev, self.t = None, 0.0

    def place(self, agent: int, x: np.ndarray) -> None:
        self.x[agent] = np.asarray(x, float)

    def set_active(self, active: np.ndarray) -> None:
        self.active = np.asarray(active, bool).copy()

    def step(self, u: np.ndarray, ts: float, delay: float = 0.0) -> np.ndarray:
        u = np.asarray(u, float)
        w = self.wind(self.t)
        if delay > 0 and self.u_prev is not None:
            d = min(delay, ts)
            x = _euler_wind(self.x, self.u_prev, self.model, d, w)
            x = _euler_wind(x, u, self.model, ts - d, w) if d < ts else x
        else:
            x = _euler_wind(self.x, u, self.model, ts, w)
        if self.noise == "process":
            x = x + swarm_noise(self.rng, self.x.shape, self.std, self.active)
        self.x, self.u_prev, self.t = x, u.copy(), self.t + ts
        return self.x.copy()

    def measured(self, rng: np.random.Generator) -> np.ndarray:
        if self.noise == "measurement":
            return self.x + swarm_noise(rng, self.x.shape, self.std, self.active)
        return self.x.copy()

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "vehicle": None,
            "noise_mode": self.noise,
            "wind": self.wind_spec.to_dict(),
            "model": self.model.to_dict(),
            "spec": None if self.spec is None else self.spec.to_dict(),
        }


# --------------------------------------------------------------------------- rotorpy


def _import_rotorpy(vehicle: str) -> tuple[Any, dict]:
    """rotorpy's Multirotor class and the vehicle's parameter dict; PlantUnavailable with the
    install hint when rotorpy (or scipy) is missing."""
    if vehicle not in VEHICLES:
        raise ValueError(f"unknown vehicle {vehicle!r} (one of {', '.join(VEHICLES)})")
    try:  # import_module: rotorpy ships no type information
        multirotor = importlib.import_module("rotorpy.vehicles.multirotor")
        params = importlib.import_module(f"rotorpy.vehicles.{vehicle}_params")
    except ImportError as e:
        raise PlantUnavailable(f"{INSTALL_HINT} ({e})") from e
    return multirotor.Multirotor, dict(params.quad_params)


def attitude_quaternion(phi: float, theta: float) -> np.ndarray:
    """rotorpy's ``cmd_q`` ([i, j, k, w]) for roll ``phi`` and pitch ``theta``, yaw 0:
    R = Ry(theta) Rx(phi), whose thrust axis is the prediction model's
    [cos phi sin theta, -sin phi, cos phi cos theta]."""
    cp, sp, ct, st = math.cos(phi / 2), math.sin(phi / 2), math.cos(theta / 2), math.sin(theta / 2)
    # q = q_y(theta) * q_x(phi)
    return np.array([ct * sp, st * cp, -st * sp, ct * cp])


def model_state(state: dict) -> np.ndarray:
    """The prediction model's state (8,) of a rotorpy state dict: position, velocity and
    phi = atan2(R32, R33), theta = asin(-R31) of the attitude."""
    qx, qy, qz, qw = (float(c) for c in state["q"])
    r31 = 2 * (qx * qz - qw * qy)
    r32 = 2 * (qy * qz + qw * qx)
    r33 = 1 - 2 * (qx * qx + qy * qy)
    phi = math.atan2(r32, r33)
    theta = math.asin(max(-1.0, min(1.0, -r31)))
    return np.concatenate([state["x"], state["v"], [phi, theta]]).astype(float)


class RotorpyPlant:
    """rotorpy's quadrotor, one ``Multirotor`` per agent, commanded through ``cmd_ctatt``:
    thrust = mass * T, attitude from (phi_ref, theta_ref) with yaw 0; integrated in steps of
    at most ``inner_dt`` seconds inside each period (rotorpy holds the motor commands over a
    step), the wind set before each step. Starts at hover rotor speeds."""

    name = "rotorpy"

    def __init__(
        self,
        vehicle: str = "hummingbird",
        wind: WindSpec | None = None,
        inner_dt: float = 0.005,
        std: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
        noise: str = "measurement",
        g: float = 9.82,
        spec: PlantSpec | None = None,
        integrator: str = "rk4",
    ):
        if noise not in NOISE_MODES:
            raise ValueError(f"noise mode must be one of {', '.join(NOISE_MODES)}, got {noise!r}")
        if not 0 < inner_dt <= 0.01:
            raise ValueError(f"inner_dt must be in (0, 0.01] s, got {inner_dt}")
        if integrator not in INTEGRATORS:
            raise ValueError(
                f"integrator must be one of {', '.join(INTEGRATORS)}, got {integrator!r}"
            )
        self.integrator = integrator
        self.Multirotor, self.params = _import_rotorpy(vehicle)
        self.vehicle, self.inner_dt, self.noise, self.g = vehicle, float(inner_dt), noise, g
        self.std = np.zeros(NX) if std is None else np.asarray(std, float)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.wind_spec = wind or WindSpec()
        self.wind = wind_profile(self.wind_spec)
        self.spec = spec
        p = self.params
        self.mass = float(p["mass"])
        self.hover_speed = math.sqrt(self.mass * 9.81 / (p["num_rotors"] * p["k_eta"]))
        self.vehicles: list[Any] = []
        self.states: list[dict] = []
        self.u_prev: np.ndarray | None = None
        self.t = 0.0
        self.active: np.ndarray | None = None

    def reset(self, x0: np.ndarray) -> None:
        x0 = np.asarray(x0, float)
        self.vehicles, self.states = [], []
        for xi in x0:
            st = self._initial_state(xi)
            self.vehicles.append(
                self.Multirotor(self.params, initial_state=st, control_abstraction="cmd_ctatt")
            )
            self.states.append(st)
        self.u_prev, self.t = None, 0.0

    def _initial_state(self, xi: np.ndarray) -> dict:
        """rotorpy's state of a vehicle in model state ``xi`` at hover rotor speeds."""
        return {
            "x": xi[:3].copy(),
            "v": xi[3:6].copy(),
            "q": attitude_quaternion(xi[6], xi[7]),
            "w": np.zeros(3),
            "wind": np.zeros(3),
            "rotor_speeds": np.full(int(self.params["num_rotors"]), self.hover_speed),
        }

    def place(self, agent: int, x: np.ndarray) -> None:
        self.states[agent] = self._initial_state(np.asarray(x, float))

    def set_active(self, active: np.ndarray) -> None:
        self.active = np.asarray(active, bool).copy()

    def _control(self, u: np.ndarray) -> dict:
        return {"cmd_thrust": self.mass * float(u[0]), "cmd_q": attitude_quaternion(u[1], u[2])}

    def _segments(self, u: np.ndarray, ts: float, delay: float) -> list[tuple[np.ndarray, float]]:
        """(input, duration) pieces of one period, each split into steps <= inner_dt."""
        pieces = [(u, ts)]
        if delay > 0 and self.u_prev is not None:
            d = min(delay, ts)
            pieces = [(self.u_prev, d), (u, ts - d)]
        out = []
        for ui, dur in pieces:
            n = int(math.ceil(dur / self.inner_dt - 1e-9))
            out += [(ui, dur / n)] * n if n > 0 else []
        return out

    def step(self, u: np.ndarray, ts: float, delay: float = 0.0) -> np.ndarray:
        u = np.asarray(u, float).reshape(-1, NU)
        t = self.t
        for ui_all, dt in self._segments(u, ts, delay):
            wind = self.wind(t)
            for i, veh in enumerate(self.vehicles):
                self.states[i]["wind"] = wind
                ctl = self._control(ui_all[i])
                if self.integrator == "rk4":
                    self.states[i] = _rk4_step(veh, self.states[i], ctl, dt)
                else:
                    self.states[i] = veh.step(self.states[i], ctl, dt)
            t += dt
        if self.noise == "process":
            self._perturb()
        self.u_prev, self.t = u.copy(), self.t + ts
        return self.true_state()

    def _perturb(self) -> None:
        """Process noise: position and velocity offsets, a small roll/pitch rotation."""
        for i, st in enumerate(self.states):
            if self.active is not None and not self.active[i]:
                continue  # out of the swarm: no draw (slot order, as a smaller build)
            w = self.rng.standard_normal(NX) * self.std
            st["x"] = st["x"] + w[:3]
            st["v"] = st["v"] + w[3:6]
            dq = attitude_quaternion(w[6], w[7])
            st["q"] = _qmul(st["q"], dq)

    def true_state(self) -> np.ndarray:
        """The model state (Na, 8) of every vehicle now."""
        return np.stack([model_state(s) for s in self.states])

    def measured(self, rng: np.random.Generator) -> np.ndarray:
        x = self.true_state()
        if self.noise == "measurement":
            return x + swarm_noise(rng, x.shape, self.std, self.active)
        return x

    def describe(self) -> dict[str, Any]:
        rotorpy = importlib.import_module("rotorpy")
        return {
            "name": self.name,
            "vehicle": self.vehicle,
            "noise_mode": self.noise,
            "wind": self.wind_spec.to_dict(),
            "inner_dt": self.inner_dt,
            "integrator": self.integrator,
            "mass": self.mass,
            "hover_rotor_speed": self.hover_speed,
            "control_abstraction": "cmd_ctatt",
            "aero": True,
            "rotorpy": getattr(rotorpy, "__version__", "3.0.0"),
            "spec": None if self.spec is None else self.spec.to_dict(),
        }


def _rk4_step(veh: Any, state: dict, control: dict, dt: float) -> dict:
    """rotorpy's ``Multirotor.step`` with one classical RK4 step of its own dynamics
    (``_s_dot_fn``) instead of scipy's adaptive RK45: the same model and motor-command hold,
    about 5x cheaper (docs/plant.md, "Cost")."""
    cmd = np.clip(
        veh.get_cmd_motor_speeds(state, control), veh.rotor_speed_min, veh.rotor_speed_max
    )
    s = veh._pack_state(state)
    k1 = veh._s_dot_fn(0.0, s, cmd)
    k2 = veh._s_dot_fn(0.0, s + 0.5 * dt * k1, cmd)
    k3 = veh._s_dot_fn(0.0, s + 0.5 * dt * k2, cmd)
    k4 = veh._s_dot_fn(0.0, s + dt * k3, cmd)
    out = veh._unpack_state(s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    out["q"] = out["q"] / np.linalg.norm(out["q"])
    out["rotor_speeds"] = np.clip(out["rotor_speeds"], veh.rotor_speed_min, veh.rotor_speed_max)
    return out


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions stored [i, j, k, w]."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    q = np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )
    return q / np.linalg.norm(q)


# --------------------------------------------------------------------------- choosing one


def parse_plant_option(text: str) -> dict[str, str]:
    """``--plant`` text -> ``scenario.plant`` keys: ``model``, ``rotorpy`` or
    ``rotorpy:VEHICLE``. ValueError naming the valid values otherwise."""
    name, _, vehicle = text.strip().partition(":")
    if name not in PLANTS or (vehicle and (name != "rotorpy" or vehicle not in VEHICLES)):
        valid = ", ".join(["model", "rotorpy"] + [f"rotorpy:{v}" for v in VEHICLES])
        raise ValueError(f"--plant: unknown plant {text!r} (one of {valid})")
    out = {"name": name}
    if vehicle:
        out["vehicle"] = vehicle
    return out


def with_plant(spec: ProblemSpec, text: str) -> ProblemSpec:
    """``spec`` with ``scenario.plant`` set from a ``--plant`` text (name and vehicle)."""
    if spec.scenario is None:
        raise ValueError(f"problem {spec.name!r} has no scenario section to fly a plant in")
    keys = parse_plant_option(text)
    plant = spec.scenario.plant.replace(**keys)
    return spec.replace(scenario=spec.scenario.replace(plant=plant))


def noise_mode(p: PlantSpec) -> str:
    """The effective noise mode: the given one, else process (model) / measurement (rotorpy)."""
    if p.noise_mode is not None:
        return p.noise_mode
    return "process" if p.name == "model" else "measurement"


def make_plant(spec: ProblemSpec, rng: np.random.Generator) -> Plant:
    """The plant ``spec.scenario.plant`` describes; process noise draws from ``rng``."""
    if spec.scenario is None:
        raise ValueError(f"problem {spec.name!r} has no scenario section to fly a plant in")
    p = spec.scenario.plant
    std = noise_vector(spec)
    if p.name == "model":
        return ModelPlant(spec.model, std, rng, noise_mode(p), p.wind, spec=p)
    if p.name == "rotorpy":
        return RotorpyPlant(
            p.vehicle, p.wind, p.inner_dt, std, rng, noise_mode(p), spec.model.g, p, p.integrator
        )
    raise ValueError(f"unknown plant {p.name!r} (one of {', '.join(PLANTS)})")


__all__ = [
    "INSTALL_HINT",
    "INTEGRATORS",
    "NOISE_MODES",
    "PLANTS",
    "VEHICLES",
    "ModelPlant",
    "Plant",
    "RotorpyPlant",
    "attitude_quaternion",
    "make_plant",
    "model_state",
    "noise_mode",
    "noise_vector",
    "parse_plant_option",
    "wind_profile",
    "with_plant",
]
