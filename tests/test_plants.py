"""The plant seam (codegen/sim/plants.py): the model plant is Euler plus noise bit for bit,
rotorpy's quadrotor is driven with the documented axes and signs, wind and delay act as
documented, bad plant keys are problem-file errors, and short rotorpy closed loops stay safe
and log the true and the measured states."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import PROBLEMS
from scipy.spatial.transform import Rotation

from codegen.errors import ProblemFileError
from codegen.sim.log import SimLog
from codegen.sim.loop import effective_spec, simulate
from codegen.sim.plants import (
    ModelPlant,
    RotorpyPlant,
    attitude_quaternion,
    make_plant,
    model_state,
    parse_plant_option,
    wind_profile,
    with_plant,
)
from codegen.sim.plants import noise_vector as noise_std
from codegen.spec.layout import NX
from codegen.spec.loader import load_problem, load_problem_text
from codegen.spec.models import WindSpec
from codegen.symbolic.dynamics import euler_np
from codegen.verify import metrics

G_ROTORPY = 9.81  # rotorpy's gravity


def _spec(*overrides):
    return load_problem(PROBLEMS / "formation.yaml", list(overrides))


def historic_plant_step(x, u, spec, rng, std):
    """The model plant written out by hand (the reference ModelPlant must equal):
    x(k+1) = Euler(x(k), u(k)) + w(k), w ~ N(0, diag(std^2)) drawn as (Na, 8) from rng."""
    return euler_np(x, u, spec.model, spec.horizon.ts) + rng.standard_normal(x.shape) * std


# --------------------------------------------------------------------------- the model plant


def test_model_plant_is_the_historic_plant_bit_for_bit():
    spec = _spec()
    std = noise_std(spec)
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    plant = make_plant(spec, rng_a)
    assert isinstance(plant, ModelPlant) and plant.noise == "process"
    x = np.zeros((4, NX))
    x[:, 2] = 1.0
    plant.reset(x)
    u = np.tile([9.9, 0.05, -0.03], (4, 1))
    for _ in range(20):
        x_new = plant.step(u, spec.horizon.ts)
        assert np.array_equal(plant.measured(rng_a), x_new)  # process noise: sees the state
        x = historic_plant_step(x, u, spec, rng_b, std)
        assert np.array_equal(x_new, x)


def test_measurement_noise_leaves_the_true_state_noise_free():
    spec = _spec("scenario.plant.noise_mode=measurement")
    rng = np.random.default_rng(3)
    plant = make_plant(spec, rng)
    x0 = np.zeros((4, NX))
    plant.reset(x0)
    u = np.tile([10.0, 0.1, 0.0], (4, 1))
    truth = x0
    diffs = []
    for _ in range(200):
        x = plant.step(u, 0.05)
        truth = euler_np(truth, u, spec.model, 0.05)
        assert np.array_equal(x, truth)
        diffs.append(plant.measured(rng) - x)
    std = np.std(np.concatenate(diffs), axis=0)
    np.testing.assert_allclose(std, noise_std(spec), rtol=0.1)


def test_fixed_delay_holds_the_previous_input():
    spec = _spec("scenario.plant.noise_mode=none")
    plant = make_plant(spec, np.random.default_rng(0))
    x0 = np.zeros((4, NX))
    plant.reset(x0)
    u0, u1 = np.tile([9.82, 0.0, 0.0], (4, 1)), np.tile([11.0, 0.2, -0.1], (4, 1))
    x1 = plant.step(u0, 0.05, delay=0.02)  # the first step has no previous input: no delay
    assert np.array_equal(x1, euler_np(x0, u0, spec.model, 0.05))
    x2 = plant.step(u1, 0.05, delay=0.02)
    want = euler_np(euler_np(x1, u0, spec.model, 0.02), u1, spec.model, 0.03)
    np.testing.assert_allclose(x2, want, rtol=0, atol=1e-15)


def test_model_plant_wind_acts_through_the_drag():
    spec = _spec(
        "scenario.plant.noise_mode=none",
        "scenario.plant.wind.kind=constant",
        "scenario.plant.wind.velocity=[2, 0, 0]",
    )
    plant = make_plant(spec, np.random.default_rng(0))
    plant.reset(np.zeros((4, NX)))
    for _ in range(2000):  # 100 s at hover thrust: drifts at the wind speed
        x = plant.step(np.tile([spec.model.g, 0.0, 0.0], (4, 1)), 0.05)
    np.testing.assert_allclose(x[:, 3], 2.0, atol=1e-3)


# --------------------------------------------------------------------------- the spec


def test_plant_keys_load_and_bad_names_are_file_errors():
    text = (PROBLEMS / "formation.yaml").read_text()
    good = text + "  plant:\n    name: rotorpy\n    vehicle: crazyflie\n    wind: {kind: ladder}\n"
    spec = load_problem_text(good, "f.yaml")
    assert spec.scenario.plant.vehicle == "crazyflie"
    assert spec.scenario.plant.wind.kind == "ladder"
    n = text.count("\n")
    for bad, key, line in (
        ("    name: rotorpy\n    vehicle: bumblebee\n", "vehicle", n + 3),
        ("    wind: {kind: gale}\n", "kind", n + 2),
        ("    name: gazebo\n", "name", n + 2),
        ("    wind: {kind: ladder, min: [0, 0, 0], max: [-1, 0, 0]}\n", "max[0]", n + 2),
    ):
        with pytest.raises(ProblemFileError) as e:
            load_problem_text(text + "  plant:\n" + bad, "f.yaml")
        msg = str(e.value)
        assert f"f.yaml:{line}" in msg and "scenario.plant." in msg and key in msg, msg


def test_plant_option_parses_and_names_the_valid_values():
    assert parse_plant_option("rotorpy:crazyflie") == {"name": "rotorpy", "vehicle": "crazyflie"}
    assert parse_plant_option("model") == {"name": "model"}
    spec = with_plant(_spec(), "rotorpy")
    assert spec.scenario.plant.name == "rotorpy" and spec.scenario.plant.vehicle == "hummingbird"
    for bad in ("rotorpi", "rotorpy:bee", "model:hummingbird"):
        with pytest.raises(ValueError, match="rotorpy:crazyflie"):
            parse_plant_option(bad)


def test_old_logs_without_the_new_fields_load():
    spec = _spec()
    d = {
        "t": [0.0, 0.05],
        "x": np.zeros((2, 4, NX)).tolist(),
        "u": np.zeros((1, 4, 3)).tolist(),
        "x_ref": np.zeros((1, 4, NX)).tolist(),
        "u_prev0": np.zeros((4, 3)).tolist(),
        "obstacles": [],
        "solve_time_ms": [1.0],
        "roundtrip_ms": [1.0],
        "outer_iterations": [1],
        "inner_iterations": [1],
        "f_inf": [0.0],
        "exit_status": ["Converged"],
        "problem": spec.to_dict(),
        "scenario": spec.scenario.to_dict(),
        "seed": 0,
        "transport": "tcp",
    }
    del d["problem"]["scenario"]["plant"]
    log = SimLog.from_dict(json.loads(json.dumps(d)))
    assert log.x_measured is None and log.plant is None
    assert log.spec().scenario.plant.name == "model"


# --------------------------------------------------------------------------- rotorpy


def test_quaternion_and_angles_match_scipy():
    for phi, theta in ((0.1, 0.0), (0.0, -0.2), (0.3, 0.25), (-0.35, 0.1)):
        q = attitude_quaternion(phi, theta)
        want = Rotation.from_euler("ZYX", [0, theta, phi]).as_quat()
        np.testing.assert_allclose(q, want, atol=1e-15)
        r = Rotation.from_quat(q).as_matrix()  # thrust axis of the prediction model
        axis = [np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)]
        np.testing.assert_allclose(r[:, 2], axis, atol=1e-15)
        st = {"x": np.zeros(3), "v": np.zeros(3), "q": q}
        np.testing.assert_allclose(model_state(st)[6:], [phi, theta], atol=1e-12)


@pytest.mark.parametrize("vehicle", ["hummingbird", "crazyflie"])
def test_rotorpy_axes_and_signs(vehicle):
    """T = g hovers; +theta accelerates towards +x, +phi towards -y (plant-facts.md)."""
    out = {}
    for name, u in {
        "hover": (G_ROTORPY, 0, 0),
        "theta": (G_ROTORPY, 0, 0.1),
        "phi": (G_ROTORPY, 0.1, 0),
    }.items():
        p = RotorpyPlant(vehicle, noise="none")
        x0 = np.zeros((1, NX))
        x0[0, 2] = 1.0
        p.reset(x0)
        for _ in range(10):
            x = p.step(np.array([u], float), 0.05)
        out[name] = x[0]
    hv = out["hover"]
    assert np.all(np.abs(hv[:6] - [0, 0, 1, 0, 0, 0]) < 1e-6), hv
    assert out["theta"][3] > 0.3 and abs(out["theta"][4]) < 1e-3  # +x
    assert out["phi"][4] < -0.3 and abs(out["phi"][3]) < 1e-3  # -y
    assert abs(out["theta"][7] - 0.1) < 0.02 and abs(out["phi"][6] - 0.1) < 0.02  # tracks


def test_rk4_matches_rotorpys_own_integrator():
    """The fixed-step RK4 default stays within 2 mm (m, m/s, rad) of rotorpy's own
    Multirotor.step solved tightly, over 1 s of roll reversals."""
    xs = {}
    for integ in ("rk4", "tight"):
        p = RotorpyPlant(noise="none", integrator="rk45" if integ == "tight" else integ)
        p.reset(np.zeros((1, NX)))
        if integ == "tight":
            for v in p.vehicles:
                v.integrator_kwargs = {"method": "RK45", "rtol": 1e-10, "atol": 1e-10}
        for k in range(20):
            x = p.step(np.array([[10.0, 0.15 * (-1) ** (k // 5), 0.1]]), 0.05)
        xs[integ] = x
    np.testing.assert_allclose(xs["rk4"], xs["tight"], atol=2e-3)


def test_rotorpy_wind_profiles_are_rotorpys():
    from rotorpy.wind.default_winds import ConstantWind, LadderWind, SinusoidWind

    ts = np.arange(0.013, 9.0, 0.1)
    c = wind_profile(WindSpec(kind="constant", velocity=(2, -1, 0.5)))
    rc = ConstantWind(2, -1, 0.5)
    s = wind_profile(
        WindSpec(
            kind="sinusoid",
            velocity=(2, 0, 0),
            amplitude=(0.5, 0.3, 0.1),
            frequency=(0.2, 0.5, 1.0),
            phase=(0.1, 0, 0.3),
        )  # fmt: skip
    )
    rs = SinusoidWind(np.array([0.5, 0.3, 0.1]), np.array([0.2, 0.5, 1.0]), np.array([0.1, 0, 0.3]))
    lad = WindSpec(
        kind="ladder", min=(0, -1, 0), max=(2, 1, 0), duration=(1, 2, 1), steps=(3, 5, 1)
    )
    lw = wind_profile(lad)
    rl = LadderWind(np.array(lad.min), np.array(lad.max), np.array(lad.duration),
                    np.array(lad.steps), random_flag=False)  # fmt: skip
    rl.update(0.0, np.zeros(3))
    for t in ts:
        np.testing.assert_allclose(c(t), rc.update(t, np.zeros(3)))
        np.testing.assert_allclose(s(t), [2, 0, 0] + rs.update(t, np.zeros(3)), atol=1e-12)
        np.testing.assert_allclose(lw(t), rl.update(t, np.zeros(3)), atol=1e-12)


def test_rotorpy_constant_wind_pushes_the_vehicle_downwind():
    w = WindSpec(kind="constant", velocity=(2.0, 0.0, 0.0))
    p = RotorpyPlant(wind=w, noise="none")
    p.reset(np.zeros((1, NX)))
    for _ in range(20):  # 1 s at hover
        x = p.step(np.array([[G_ROTORPY, 0.0, 0.0]]), 0.05)
    assert 0.2 < x[0, 0] < 0.6 and abs(x[0, 1]) < 0.05, x  # plant-facts.md: about 0.40 m


# --------------------------------------------------------------------------- closed loops


@pytest.fixture(scope="module")
def formation(crates):
    spec, res = crates("formation.yaml", ("solver.max_time_ms=null",))
    return effective_spec(spec), res.crate_dir


def test_model_loop_log_reconstructs_the_historic_plant(formation):
    """Every logged step is Euler + the seed's noise draws in order (docs/model.md's plant)."""
    spec, crate = formation
    log = simulate(spec, crate, "inproc", steps=30)
    assert log.x_measured is None and log.plant["name"] == "model"
    rng, std = np.random.default_rng(spec.scenario.seed), noise_std(spec)
    for k in range(log.steps):
        w = rng.standard_normal((spec.agents, NX)) * std
        assert np.array_equal(log.x[k + 1], euler_np(log.x[k], log.u[k], spec.model, 0.05) + w)


@pytest.mark.parametrize("wind", [False, True])
def test_rotorpy_closed_loop_is_safe_and_logs_both_states(formation, wind, tmp_path):
    spec, crate = formation
    over = {"name": "rotorpy"}
    spec = with_plant(spec, "rotorpy")
    if wind:
        pl = spec.scenario.plant.replace(
            delay=0.01,
            wind=WindSpec(kind="sinusoid", velocity=(2, 0, 0), amplitude=(0.5, 0.5, 0)),
        )
        spec = spec.replace(scenario=spec.scenario.replace(plant=pl))
    log = simulate(spec, crate, "inproc", steps=60)  # 3 s: take-off and the start of the leg
    assert log.plant["name"] == over["name"] and log.plant["vehicle"] == "hummingbird"
    assert log.plant["noise_mode"] == "measurement"
    assert log.plant["wind"]["kind"] == ("sinusoid" if wind else "none")
    assert ("delays_s" in log.plant) == wind
    assert log.x_measured is not None and log.x_measured.shape == log.x.shape
    noise = (log.x_measured - log.x).reshape(-1, NX)
    np.testing.assert_allclose(noise.std(axis=0), noise_std(spec), rtol=0.25)
    pos = log.x[:, :, :3]
    assert metrics.separation_shortfall(pos, spec.separation.r_safety, 1.0) <= 0.02
    assert metrics.obstacle_penetration(pos, log.obstacles) <= 0.02
    assert np.all(np.abs(pos[-1, :, 2] - 1.0) < 0.3)  # took off to about 1 m
    back = SimLog.load(log.save(tmp_path))
    np.testing.assert_array_equal(back.x_measured, log.x_measured)
    assert back.plant == json.loads(json.dumps(log.plant))
    assert back.spec().scenario.plant == spec.scenario.plant
