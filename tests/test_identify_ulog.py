"""Identification from PX4 ULogs (codegen/identify/ulog.py), on ULog files written here by
tests/support/ulog_writer.py: a yawing model-plant flight recovers its parameters after the
frame and thrust conversions, hand-derived samples pin every sign and conversion, and every
refusal names its reason."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PROBLEMS
from support.px4_flight import px4_topics, write_px4

from codegen.errors import IdentificationError
from codegen.identify.fit import identify
from codegen.identify.samples import write_csv
from codegen.identify.ulog import read_ulog
from codegen.spec.models import ModelSpec
from codegen.symbolic.dynamics import continuous_np, euler_np

TRUE = ModelSpec(tau_phi=0.3, tau_theta=0.4, K_phi=0.9, K_theta=1.1, damping=(0.15, 0.25, 0.3))
PAPER_STD = np.array([0.01] * 3 + [0.005] * 3 + [0.001] * 2)
TS = 0.05
G = TRUE.g


def _to_world(v: np.ndarray, psi: float) -> np.ndarray:
    """Heading frame (forward, left, up) -> fixed frame (north, west, up), NED yaw psi."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def _to_heading(v: np.ndarray, psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def yawing_flight(seconds: float = 40.0, seed: int = 3, roll: bool = True):
    """One vehicle flying the prediction model in its heading frame while its heading turns
    (NED yaw 2.5 + sin(0.25 t), through +-pi): random input steps every 0.5 s near hover.
    Returns t, measured fixed-frame states (K+1, 8) (sensor noise = the paper's / 10),
    inputs (K, 3), yaw (K+1,)."""
    rng = np.random.default_rng(seed)
    k_max = int(round(seconds / TS))
    t = np.arange(k_max + 1) * TS
    yaw = np.angle(np.exp(1j * (2.5 + np.sin(0.25 * t))))
    x = np.zeros(8)
    x[2] = 1.0
    xs, us = [x.copy()], []
    u = np.array([G, 0.0, 0.0])
    for k in range(k_max):
        xh = x.copy()
        xh[3:6] = _to_heading(x[3:6], yaw[k])
        if k % 10 == 0:
            u = np.array(
                [
                    G + rng.uniform(-1.5, 1.5) - xh[5] - 0.5 * (x[2] - 1),
                    (rng.uniform(-0.3, 0.3) + 0.05 * xh[4]) * roll,
                    rng.uniform(-0.3, 0.3) - 0.05 * xh[3],
                ]
            )
        nxt = euler_np(xh[None], u[None], TRUE, TS)[0]
        x = nxt.copy()
        x[0:3] = xs[-1][0:3] + TS * _to_world(xh[3:6], yaw[k])
        x[3:6] = _to_world(nxt[3:6], yaw[k])
        xs.append(x.copy())
        us.append(u.copy())
    xm = np.stack(xs) + rng.standard_normal((k_max + 1, 8)) * PAPER_STD / 10
    return t, xm, np.stack(us), yaw


@pytest.fixture(scope="module")
def flight():
    return yawing_flight()


@pytest.fixture(scope="module")
def ulog(flight, tmp_path_factory):
    t, x, u, yaw = flight
    topics = px4_topics(t, x, u, yaw, hover=0.42, takeoff_s=1.0, hover_estimate=0.42)
    return write_px4(tmp_path_factory.mktemp("ulog") / "flight.ulg", topics, {"MPC_THR_HOVER": 0.6})


def _check_recovered(m: ModelSpec) -> None:
    for name in ("tau_phi", "tau_theta", "K_phi", "K_theta"):
        assert getattr(m, name) == pytest.approx(getattr(TRUE, name), rel=0.02), name
    for got, want in zip(m.damping, TRUE.damping, strict=True):
        assert got == pytest.approx(want, rel=0.05)


def test_recovers_the_parameters_of_a_yawing_flight(ulog):
    m = identify(ulog)
    _check_recovered(m.model)
    # landed for the first second: 20 samples dropped, the rest one stretch
    assert m.fit.transitions == 800 - 20
    assert all(v > 0.99 for v in m.fit.r2.values()), m.fit.r2


def test_without_the_heading_rotation_of_sample_k_the_fit_is_wrong(flight, tmp_path):
    """The check above would fail had v[k+1] been rotated into its own heading frame."""
    t, x, u, yaw = flight
    fl = read_ulog(write_px4(tmp_path / "f.ulg", px4_topics(t, x, u, yaw)), 0, TS, G)
    own = fl[0].x[1:, 3:6]
    assert np.abs(fl[0].next_states[:, 3:6] - own).max() > 0.01


def test_several_files_are_several_agents(flight, ulog, tmp_path):
    t, x, u, yaw = yawing_flight(seed=7)
    other = write_px4(tmp_path / "b.ulg", px4_topics(t, x, u, yaw, hover=0.5))
    m = identify([ulog, other], per_agent=True)
    assert m.agents is not None and sorted(m.agents) == [0, 1]
    _check_recovered(m.model)
    for f in m.agents.values():
        _check_recovered(f.model)


# --------------------------------------------------------------------------- hand-derived


def _constant(tmp_path, n: int = 30, **edits):
    """A log of n samples at 20 Hz hovering still (yaw 0, hover thrust 0.5), then each
    ``topic.field=value`` edit applied to every sample; the flights read back."""
    t = np.arange(n) * TS
    x = np.zeros((n, 8))
    u = np.tile([G, 0.0, 0.0], (n - 1, 1))
    topics = px4_topics(t, x, u)
    for key, value in edits.items():
        topic, name = key.split("__")
        arr = topics[topic][name]
        topics[topic][name] = np.broadcast_to(np.asarray(value, float), arr.shape).copy()
    return read_ulog(write_px4(tmp_path / "c.ulg", topics), 0, TS, G)


def test_a_pitch_of_minus_0_1_accelerates_towards_plus_x(tmp_path):
    q = [math.cos(-0.05), 0.0, math.sin(-0.05), 0.0]  # FRD pitch -0.1 rad, nose down
    (fl,) = _constant(tmp_path, vehicle_attitude__q=q, vehicle_attitude_setpoint__q_d=q)
    assert fl.x[0, 7] == pytest.approx(0.1, abs=1e-6) and fl.x[0, 6] == pytest.approx(0, abs=1e-7)
    assert fl.u[0, 2] == pytest.approx(0.1, abs=1e-6)  # theta_ref alike
    # PX4: thrust -T along body z; R = Ry(-0.1) sends (0, 0, -1) to (sin 0.1, 0, -cos 0.1)
    north = G * math.sin(0.1)
    acc = continuous_np(fl.x[:1], fl.u[:1], TRUE.replace(damping=(0, 0, 0)))[0]
    assert acc[3] == pytest.approx(north, rel=1e-5) and acc[3] > 0


def test_a_roll_of_plus_0_1_accelerates_towards_minus_y(tmp_path):
    q = [math.cos(0.05), math.sin(0.05), 0.0, 0.0]  # FRD roll +0.1 rad, right side down
    (fl,) = _constant(tmp_path, vehicle_attitude__q=q, vehicle_attitude_setpoint__q_d=q)
    assert fl.x[0, 6] == pytest.approx(0.1, abs=1e-6) and fl.u[0, 1] == pytest.approx(0.1)
    # NED: Rx(0.1) sends (0, 0, -1) to (0, sin 0.1, -cos 0.1): east = right = -y (y left)
    acc = continuous_np(fl.x[:1], fl.u[:1], TRUE.replace(damping=(0, 0, 0)))[0]
    assert acc[4] == pytest.approx(-G * math.sin(0.1), rel=1e-5) and acc[4] < 0


def test_z_is_minus_z_ned_and_positions_stay_fixed(tmp_path):
    half = math.pi / 4  # NED yaw +90 deg: facing east
    (fl,) = _constant(
        tmp_path,
        vehicle_local_position__x=3.0,
        vehicle_local_position__y=4.0,
        vehicle_local_position__z=-2.0,
        vehicle_local_position__vz=-0.5,
        vehicle_attitude__q=[math.cos(half), 0, 0, math.sin(half)],
    )
    assert fl.x[0, :3] == pytest.approx([3.0, -4.0, 2.0])  # north, west, up: not rotated
    assert fl.x[0, 5] == pytest.approx(0.5)  # climbing


def test_velocities_turn_into_the_heading_frame_of_sample_k(tmp_path):
    t = np.arange(30) * TS
    x = np.zeros((30, 8))
    x[:, 4] = -2.0  # 2 m/s east (y west)
    x[15:, 3] = 1.0  # from sample 15 also 1 m/s north
    topics = px4_topics(t, x, np.tile([G, 0, 0], (29, 1)), yaw=np.full(30, math.pi / 2))
    (fl,) = read_ulog(write_px4(tmp_path / "h.ulg", topics), 0, TS, G)
    # facing east: east is forward, north is left
    assert fl.x[14, 3:5] == pytest.approx([2.0, 0.0], abs=1e-6)
    assert fl.next_states[14, 3:5] == pytest.approx([2.0, 1.0], abs=1e-6)


@pytest.mark.parametrize("old", [False, True])
def test_thrust_is_g_times_command_over_hover(tmp_path, old):
    t = np.arange(30) * TS
    topics = px4_topics(t, np.zeros((30, 8)), np.tile([G, 0, 0], (29, 1)), old_thrust=old)
    field = "thrust" if old else "thrust_body"
    sp = topics["vehicle_attitude_setpoint"]
    sp[field] = sp[field] * 0 + (0.4 if old else np.array([0.0, 0.0, -0.4]))
    (fl,) = read_ulog(write_px4(tmp_path / "t.ulg", topics), 0, TS, G)
    assert fl.u[:-1, 0] == pytest.approx(G * 0.4 / 0.5)  # MPC_THR_HOVER 0.5


def test_hover_thrust_order_option_then_estimate_then_parameter(tmp_path):
    t = np.arange(30) * TS
    u = np.tile([G, 0, 0], (29, 1))  # command 0.5 (hover 0.5 in the writer)
    path = write_px4(
        tmp_path / "h.ulg", px4_topics(t, np.zeros((30, 8)), u, hover_estimate=0.4),
        {"MPC_THR_HOVER": 0.25},
    )  # fmt: skip
    assert read_ulog(path, 0, TS, G, 0.625)[0].u[0, 0] == pytest.approx(G * 0.5 / 0.625)
    assert read_ulog(path, 0, TS, G)[0].u[0, 0] == pytest.approx(G * 0.5 / 0.4)
    path = write_px4(
        tmp_path / "p.ulg", px4_topics(t, np.zeros((30, 8)), u), {"MPC_THR_HOVER": 0.25}
    )
    assert read_ulog(path, 0, TS, G)[0].u[0, 0] == pytest.approx(G * 0.5 / 0.25)


def test_resampling_interpolates_states_and_holds_inputs(tmp_path):
    """Topics at their own rates: states at 100 Hz with a jitter, setpoints at 30 Hz; the
    grid at Ts = 0.05 s interpolates vx linearly and holds the last setpoint."""
    n = 300
    t = np.sort(np.arange(n) * 0.01 + np.random.default_rng(0).uniform(0, 0.004, n))
    x = np.zeros((n, 8))
    x[:, 3] = 0.5 + 2.0 * t  # linear in t: interpolation is exact
    topics = px4_topics(t, x, np.tile([G, 0, 0], (n - 1, 1)))
    sp_t = np.arange(0, 3, 1 / 30)
    roll = 0.01 * np.arange(len(sp_t))
    sp_u = np.column_stack([np.full(len(sp_t), G), roll, np.zeros(len(sp_t))])
    sp_x = np.zeros((len(sp_t) + 1, 8))
    sp = px4_topics(np.append(sp_t, 3.0), sp_x, sp_u)["vehicle_attitude_setpoint"]
    topics["vehicle_attitude_setpoint"] = sp
    (fl,) = read_ulog(write_px4(tmp_path / "r.ulg", topics), 0, TS, G)
    assert np.diff(fl.t) == pytest.approx(TS)
    assert fl.x[:, 3] == pytest.approx(0.5 + 2.0 * (fl.t - 20.0), abs=1e-5)
    held = roll[np.searchsorted(sp_t + 20.0, fl.t + 1e-9, side="right") - 1]
    assert fl.u[:, 1] == pytest.approx(held, abs=1e-6)


def test_invalid_samples_are_dropped_and_resets_split(flight, tmp_path):
    t, x, u, yaw = flight
    topics = px4_topics(t, x, u, yaw)
    pos, att = topics["vehicle_local_position"], topics["vehicle_attitude"]
    pos["v_z_valid"] = pos["v_z_valid"].copy()
    pos["v_z_valid"][100:110] = False  # samples 100..109 dropped
    pos["xy_reset_counter"] = (np.arange(len(t)) >= 300).astype(np.uint8)
    att["quat_reset_counter"] = (np.arange(len(t)) >= 500).astype(np.uint8)
    fls = read_ulog(write_px4(tmp_path / "v.ulg", topics), 0, TS, G)
    assert [(len(f.t), round(f.t[0] - 20.0, 2)) for f in fls] == [
        (100, 0.0), (190, 5.5), (200, 15.0), (301, 25.0),
    ]  # fmt: skip
    _check_recovered(identify(tmp_path / "v.ulg").model)


# --------------------------------------------------------------------------- refusals


@pytest.fixture()
def topics(flight):
    t, x, u, yaw = flight
    return px4_topics(t, x, u, yaw)


@pytest.mark.parametrize(
    "topic",
    ["vehicle_local_position", "vehicle_attitude", "vehicle_attitude_setpoint",
     "vehicle_land_detected"],
)  # fmt: skip
def test_a_missing_topic_is_named(topics, tmp_path, topic):
    del topics[topic]
    with pytest.raises(IdentificationError, match=rf"f.ulg: no topic {topic} in the log"):
        identify(write_px4(tmp_path / "f.ulg", topics))


@pytest.mark.parametrize(
    ("topic", "field", "named"),
    [
        ("vehicle_local_position", "vz", "vz"),
        ("vehicle_local_position", "xy_valid", "xy_valid"),
        ("vehicle_local_position", "vxy_reset_counter", "vxy_reset_counter"),
        ("vehicle_attitude", "q", r"q\[0\]"),
        ("vehicle_attitude", "quat_reset_counter", "quat_reset_counter"),
        ("vehicle_attitude_setpoint", "q_d", r"q_d\[0\]"),
        ("vehicle_attitude_setpoint", "thrust_body", r"thrust_body\[2\] \(nor thrust"),
        ("vehicle_land_detected", "landed", "landed"),
    ],
)
def test_a_missing_field_is_named(topics, tmp_path, topic, field, named):
    del topics[topic][field]
    with pytest.raises(IdentificationError, match=rf"topic {topic} has no field {named}"):
        identify(write_px4(tmp_path / "f.ulg", topics))


def test_a_vehicle_that_never_leaves_the_ground(topics, tmp_path):
    land = topics["vehicle_land_detected"]
    land["landed"] = np.ones_like(land["landed"])
    with pytest.raises(IdentificationError, match=r"never leaves the ground"):
        identify(write_px4(tmp_path / "f.ulg", topics))


def test_too_few_airborne_samples(flight, tmp_path):
    t, x, u, yaw = flight
    path = write_px4(tmp_path / "f.ulg", px4_topics(t, x, u, yaw, takeoff_s=39.5))
    with pytest.raises(IdentificationError, match=r"too few airborne samples: 10 transitions"):
        identify(path)


def test_inputs_that_do_not_excite_roll(tmp_path):
    t, x, u, yaw = yawing_flight(seconds=10, roll=False)
    path = write_px4(tmp_path / "f.ulg", px4_topics(t, x, u, yaw))
    with pytest.raises(IdentificationError, match=r"cannot identify K_phi and tau_phi"):
        identify(path)


def test_an_unknown_hover_thrust(topics, tmp_path):
    path = write_px4(tmp_path / "f.ulg", topics, params={})
    with pytest.raises(IdentificationError, match=r"hover thrust is unknown .*--hover-thrust"):
        identify(path)


@pytest.mark.parametrize("where", ["option", "estimate", "parameter"])
def test_a_hover_thrust_outside_0_1(flight, tmp_path, where):
    t, x, u, yaw = flight
    topics = px4_topics(t, x, u, yaw, hover_estimate=1.5 if where == "estimate" else None)
    path = write_px4(
        tmp_path / "f.ulg", topics, {"MPC_THR_HOVER": 0.0 if where == "parameter" else 0.5}
    )
    named = {"option": "1.2 from --hover-thrust", "estimate": "1.5 from hover_thrust_estimate",
             "parameter": "0 from parameter MPC_THR_HOVER"}[where]  # fmt: skip
    with pytest.raises(IdentificationError, match=rf"hover thrust {named}.* not in \(0, 1\)"):
        identify(path, hover_thrust=1.2 if where == "option" else None)


def test_without_pyulog_the_install_hint(ulog, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyulog", None)
    with pytest.raises(IdentificationError, match=r"pip install 'cnmpc-gen\[px4\]'"):
        identify(ulog)


def test_not_a_ulog_and_mixed_logs(ulog, tmp_path):
    bad = tmp_path / "junk.ulg"
    bad.write_bytes(b"not a log at all")
    with pytest.raises(IdentificationError, match=r"junk.ulg: not a readable ULog"):
        identify(bad)
    csv = write_csv(tmp_path / "f.csv", np.arange(3.0), np.zeros((3, 1, 8)), np.zeros((2, 1, 3)))
    with pytest.raises(IdentificationError, match=r"f.csv: several logs must all be ULogs"):
        identify([ulog, csv])


# --------------------------------------------------------------------------- the CLI


def test_identify_command_with_ulogs(ulog, tmp_path):
    from cli import main

    out, png = tmp_path / "m.yaml", tmp_path / "fit.png"
    args = ["identify", str(ulog), str(ulog), "--out", str(out), "--per-agent"]
    r = CliRunner().invoke(main, [*args, "--figure", str(png), "--problem",
                                  str(PROBLEMS / "excitation.yaml")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "tau_phi" in out.read_text() and "agent 1 alone" in out.read_text() and png.is_file()
    r = CliRunner().invoke(main, [*args, "--hover-thrust", "1.5"])
    assert r.exit_code == 2 and "hover thrust 1.5 from --hover-thrust" in r.output


def test_ts_sets_the_time_base(ulog):
    (fl,) = read_ulog(ulog, 0, 0.1, G)
    assert np.diff(fl.t) == pytest.approx(0.1) and len(fl.t) == 401 - 10  # 40 s, landed 1 s
