"""`cnmpc-gen export --format rosbag2` (codegen.report.rosbag): a flight's log as a ROS 2 bag.

The bags are read back with rosbags and, independently, with the mcap library and its ROS 2
decoder (mcap-ros2-support), and every message is checked against the log itself: counts,
stamps and values. The flight is synthetic (no solver): a changing world with every field a
log can hold (measured states, plans with a step without one, moving obstacles and an empty
slot, a trajectory build's windows, an agent out of the swarm for a while).
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import ROOT

from cli import main
from codegen.errors import ExportError, MissingExtra
from codegen.report import rosbag
from codegen.report.ros_types import FRAME, INPUT_MSG, INPUT_TYPE, attitude_quaternion
from codegen.report.rosbag import BAG_NAME, export_run, typestore, write_bag
from codegen.sim.log import SimLog

NA, K, N, TS = 3, 12, 4, 0.05
OUT_AGENT, OUT_STEPS = 1, range(4, 8)  # agent 1 is out of the swarm at t[4] .. t[7]
NO_PLAN_STEP = 6
STATUSES = ["Converged"] * 8 + ["Infeasible", "NotConvergedIterations", "NoAnswer", "Converged"]


def synthetic_log(na: int = NA, k: int = K, n: int = N, seed: int = 0) -> SimLog:
    """A flight without a solver, holding every field the export reads."""
    rng = np.random.default_rng([seed, 30])
    x = rng.normal(size=(k + 1, na, 8))
    x[..., 6:] *= 0.2
    active = np.ones((k + 1, na), bool)
    if na > OUT_AGENT and k > OUT_STEPS[-1]:
        active[list(OUT_STEPS), OUT_AGENT] = False
    obs = np.zeros((k + 1, 2, 7))
    obs[:, 0] = [3.0, 0.0, 1.0, 0.5, 4.0, -0.4, 0.1]
    obs[:, 0, 0] += -0.4 * TS * np.arange(k + 1)  # slot 0 moves; slot 1 is empty (r = 0)
    obs[:, 0, 1] += 0.1 * TS * np.arange(k + 1)
    pred = rng.normal(size=(k, n, na, 3))
    if k > NO_PLAN_STEP:
        pred[NO_PLAN_STEP] = np.nan
    statuses = (STATUSES * (k // len(STATUSES) + 1))[:k]
    return SimLog(
        t=np.arange(k + 1) * TS,
        x=x,
        u=rng.normal(size=(k, na, 3)) + [9.82, 0, 0],
        x_ref=rng.normal(size=(k, na, 8)),
        u_prev0=np.tile([9.82, 0.0, 0.0], (na, 1)),
        obstacles=obs[0, :, :5],
        solve_time_ms=rng.uniform(1, 20, k),
        roundtrip_ms=rng.uniform(1, 20, k),
        outer_iterations=rng.integers(1, 9, k),
        inner_iterations=rng.integers(10, 99, k),
        f_inf=rng.uniform(0, 1e-3, k),
        exit_status=statuses,
        problem={"separation": {"r_safety": 0.4, "half_height": 1.0}},
        scenario={},
        seed=seed,
        transport="synthetic",
        recovered=[s == "NoAnswer" for s in statuses],
        predictions=pred,
        x_measured=x + rng.normal(scale=0.01, size=x.shape),
        grad_evaluations=rng.integers(10, 99, k),
        max_depth=rng.uniform(0, 1e-3, k),
        num_violated=rng.integers(0, 3, k),
        obstacles_true=obs,
        obstacles_sent=obs[:-1],
        active=active,
        windows=rng.normal(size=(k, n + 1, na, 8)),
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[SimLog, Path]:
    """The synthetic flight saved as a run folder and exported (MCAP) into it."""
    run_dir = tmp_path_factory.mktemp("run")
    synthetic_log().save(run_dir)
    log = SimLog.load(run_dir)  # the export reads it back from log.json: compare with that
    res = export_run(run_dir)
    assert res.bag == run_dir / BAG_NAME and (res.bag / f"{BAG_NAME}.mcap").is_file()
    return log, res.bag


# --------------------------------------------------------------------------- readers


def read_rosbags(bag: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log time ns, message)] through rosbags (either storage)."""
    from rosbags.rosbag2 import Reader

    store = typestore()
    out: dict[str, list[tuple[int, Any]]] = {}
    with Reader(bag) as reader:
        for conn, ns, raw in reader.messages():
            out.setdefault(conn.topic, []).append((ns, store.deserialize_cdr(raw, conn.msgtype)))
    return out


def read_mcap(bag: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log time ns, message)] through mcap and mcap_ros2's decoder alone (the
    schemas, the project's type included, come from the file)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[tuple[int, Any]]] = {}
    with open(bag / f"{bag.name}.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


# --------------------------------------------------------------------------- the check


def _ns(t: float) -> int:
    return round(t * 1e9)


def _stamp(msg: Any) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _xyz(p: Any) -> list[float]:
    return [p.x, p.y, p.z]


def _check_poses(log: SimLog, msgs: dict, name: str, states: np.ndarray) -> None:
    act = log.active_mask()
    for i in range(log.agents):
        got = msgs[f"/agent_{i}/{name}"]
        ks = [k for k in range(K + 1) if act[k, i]]
        assert [ns for ns, _ in got] == [_ns(log.t[k]) for k in ks]
        for (_, m), k in zip(got, ks, strict=True):
            assert _stamp(m) == _ns(log.t[k]) and m.header.frame_id == FRAME
            assert _xyz(m.pose.position) == list(states[k, i, :3])  # float64: exact
            q = m.pose.orientation
            want = attitude_quaternion(states[k, i, 6], states[k, i, 7])
            np.testing.assert_allclose([q.x, q.y, q.z, q.w], want, rtol=0, atol=1e-15)


def _check_steps(log: SimLog, msgs: dict) -> None:
    act = log.active_mask()
    for i in range(log.agents):
        inputs = msgs[f"/agent_{i}/input"]
        ks = [k for k in range(K) if act[k, i]]
        assert [ns for ns, _ in inputs] == [_ns(log.t[k]) for k in ks]
        for (_, m), k in zip(inputs, ks, strict=True):
            assert [m.thrust, m.roll_ref, m.pitch_ref] == list(log.u[k, i])
        plans = msgs[f"/agent_{i}/plan"]
        ks = [k for k in ks if k != NO_PLAN_STEP]
        assert [_stamp(m) for _, m in plans] == [_ns(log.t[k]) for k in ks]
        for (_, m), k in zip(plans, ks, strict=True):
            assert [_xyz(p.pose.position) for p in m.poses] == log.predictions[k, :, i].tolist()
            assert [_stamp(p) for p in m.poses] == [_ns(log.t[k] + j * TS) for j in range(1, N + 1)]
    diags = msgs["/diagnostics"]
    assert [ns for ns, _ in diags] == [_ns(t) for t in log.t[:-1]]
    for k, (_, m) in enumerate(diags):
        (st,) = m.status
        assert (st.name, st.message) == ("cnmpc/solver", log.exit_status[k])
        want_level = {"Converged": 0, "Infeasible": 1}.get(log.exit_status[k], 2)
        assert st.level in (want_level, bytes([want_level]))  # a byte: int or bytes by reader
        vals = {kv.key: kv.value for kv in st.values}
        assert float(vals["solve_time_ms"]) == log.solve_time_ms[k]
        assert int(vals["outer_iterations"]) == log.outer_iterations[k]
        assert float(vals["max_depth"]) == log.max_depth[k]
        assert vals["recovered"] == ("true" if log.recovered[k] else "false")
        assert int(vals["active_agents"]) == act[k].sum()


def _check_markers(log: SimLog, msgs: dict) -> None:
    act, rows = log.active_mask(), log.obstacle_rows()
    obstacles, agents = msgs["/obstacles"], msgs["/agents"]
    assert [ns for ns, _ in obstacles] == [ns for ns, _ in agents] == [_ns(t) for t in log.t]
    for k, (_, m) in enumerate(obstacles):
        moving, empty = m.markers
        assert (moving.action, moving.type, empty.action) == (0, 3, 2)
        assert _xyz(moving.pose.position) == list(rows[k, 0, :3])  # moves: the true row
        assert _xyz(moving.scale) == [1.0, 1.0, 4.0]
    for k, (_, m) in enumerate(agents):
        assert [mk.action for mk in m.markers] == [0 if a else 2 for a in act[k]]
        for i, mk in enumerate(m.markers):
            if act[k, i]:
                assert _xyz(mk.pose.position) == list(log.x[k, i, :3])
    refs = msgs["/references"]
    assert len(refs) == K
    for k, (_, m) in enumerate(refs):
        by = {(mk.ns, mk.id): mk for mk in m.markers}
        for i in range(log.agents):
            dot, strip = by[("reference", i)], by[("window", i)]
            assert (dot.action, strip.action) == ((0, 0) if act[k, i] else (2, 2))
            if act[k, i]:  # a trajectory build: the window's row 0, and the whole window
                assert _xyz(dot.pose.position) == list(log.windows[k, 0, i, :3])
                assert [_xyz(p) for p in strip.points] == log.windows[k, :, i, :3].tolist()


def check_bag(log: SimLog, msgs: dict[str, list[tuple[int, Any]]]) -> None:
    """Every topic's messages equal the log: counts, stamps (log time = header stamp =
    flight time) and values."""
    expected = {"/diagnostics", "/agents", "/obstacles", "/references"}
    for i in range(log.agents):
        expected |= {f"/agent_{i}/{t}" for t in ("pose", "pose_measured", "input", "plan")}
    assert set(msgs) == expected
    for topic, got in msgs.items():
        stamps = [ns for ns, _ in got]
        assert stamps == sorted(stamps), topic
        for ns, m in got:  # a MarkerArray has no header: its markers do
            for h in [mk.header for mk in m.markers] if hasattr(m, "markers") else [m.header]:
                assert h.stamp.sec * 10**9 + h.stamp.nanosec == ns, topic
                assert h.frame_id == FRAME, topic
    _check_poses(log, msgs, "pose", log.x)
    assert log.x_measured is not None
    _check_poses(log, msgs, "pose_measured", log.x_measured)
    _check_steps(log, msgs)
    _check_markers(log, msgs)


# --------------------------------------------------------------------------- tests


def test_quaternion_hand_derived_sample():
    """phi = theta = pi/2: every half-angle sine and cosine is 1/sqrt(2), so by hand
    q = q_y(theta) q_x(phi) = (x, y, z, w) = (1/2, 1/2, -1/2, 1/2); a pure roll and a pure
    pitch are rotations about x and y."""
    np.testing.assert_allclose(
        attitude_quaternion(math.pi / 2, math.pi / 2), [0.5, 0.5, -0.5, 0.5], atol=1e-15
    )
    np.testing.assert_allclose(
        attitude_quaternion(0.3, 0.0), [math.sin(0.15), 0, 0, math.cos(0.15)], atol=1e-15
    )
    np.testing.assert_allclose(
        attitude_quaternion(0.0, -0.2), [0, math.sin(-0.1), 0, math.cos(0.1)], atol=1e-15
    )


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    u = np.array([x, y, z])
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


def test_quaternion_is_the_models_attitude():
    """The pose's body z axis is the model's thrust direction (docs/model.md): positive
    pitch tilts it towards +x, positive roll towards -y; unit quaternions."""
    rng = np.random.default_rng(3)
    for phi, theta in rng.uniform(-1.2, 1.2, size=(20, 2)):
        q = attitude_quaternion(phi, theta)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        thrust = [math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(phi) * math.cos(theta)]
        np.testing.assert_allclose(_rotate(q, np.array([0.0, 0, 1])), thrust, atol=1e-14)
    assert _rotate(attitude_quaternion(0, 0.3), np.array([0.0, 0, 1]))[0] > 0
    assert _rotate(attitude_quaternion(0.3, 0), np.array([0.0, 0, 1]))[1] < 0


def test_bag_read_back_with_rosbags(run):
    log, bag = run
    check_bag(log, read_rosbags(bag))


def test_bag_read_back_with_mcap_and_its_ros2_decoder(run):
    log, bag = run
    msgs = read_mcap(bag)
    check_bag(log, msgs)
    (_, first), *_ = msgs["/agent_0/input"]
    assert type(first).__name__.endswith("Input")


def test_input_type_is_written_into_the_bag(run):
    """The project's type travels in the file: its schema holds the definition's fields."""
    from mcap.reader import make_reader

    _, bag = run
    with open(bag / f"{bag.name}.mcap", "rb") as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary().schemas.values()}
    fields = [ln.split("#")[0].strip() for ln in INPUT_MSG.splitlines()]
    assert all(f in schemas[INPUT_TYPE] for f in fields if f)


def test_a_real_flight_exports(tmp_path):
    """A short real closed loop (the exact IPOPT controller: no crate to build), flown and
    exported through the command line, reads back equal to its log."""
    run_dir = tmp_path / "f2"
    fly = ["simulate", str(ROOT / "problems" / "formation.yaml"), "--controller", "ipopt"]
    fly += ["--steps", "6", "--set", "agents=2", "--no-plots", "--log-predictions"]
    res = CliRunner().invoke(main, [*fly, "--out", str(run_dir)])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, ["export", str(run_dir)])
    assert res.exit_code == 0, res.output
    log, msgs = SimLog.load(run_dir), read_mcap(run_dir / BAG_NAME)
    assert log.predictions is not None and log.steps == 6
    for i in range(2):
        poses = msgs[f"/agent_{i}/pose"]
        assert [_xyz(m.pose.position) for _, m in poses] == log.x[:, i, :3].tolist()
        assert [m.thrust for _, m in msgs[f"/agent_{i}/input"]] == log.u[:, i, 0].tolist()
        plans = [[_xyz(p.pose.position) for p in m.poses] for _, m in msgs[f"/agent_{i}/plan"]]
        assert plans == log.predictions[:, :, i].tolist()
    statuses = [m.status[0].message for _, m in msgs["/diagnostics"]]
    assert statuses == log.exit_status
    ref = msgs["/references"][0][1].markers[0]
    assert _xyz(ref.pose.position) == list(log.x_ref[0, 0, :3])  # a set-point build


def test_sqlite3_storage_readable_by_rosbags(tmp_path, run):
    log, _ = run
    bag = tmp_path / "flight"
    count = write_bag(log, bag, storage="sqlite3")
    assert (bag / "flight.db3").is_file()
    msgs = read_rosbags(bag)
    assert sum(len(v) for v in msgs.values()) == count
    check_bag(log, msgs)


def test_a_campaigns_kept_logs_export_the_same_way(tmp_path):
    camp = tmp_path / "camp"
    for name, seed in (("flight-a", 1), ("flight-b", 2)):
        synthetic_log(na=2, k=9, seed=seed).save(camp / "logs" / name)
    res = CliRunner().invoke(main, ["export", str(camp), "--format", "rosbag2"])
    assert res.exit_code == 0, res.output
    for name in ("flight-a", "flight-b"):
        bag = camp / "logs" / name / BAG_NAME
        assert str(bag) in res.output
        msgs = read_rosbags(bag)
        assert len(msgs["/agent_0/pose"]) == 10


def test_cli_out_and_storage(tmp_path, run):
    log, bag = run
    out = tmp_path / "bags" / "f1"
    args = ["export", str(bag.parent), "--out", str(out), "--storage", "sqlite3"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert (out / "f1.db3").is_file() and "messages" in res.output
    res = CliRunner().invoke(main, args)  # again: the bag is replaced
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.parent.iterdir()) == ["f1"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["export", "{tmp}/nowhere"], "no log.json"),
        (["export", "{run}", "--format", "csv"], "unknown format 'csv': one of rosbag2"),
        (["export", "{run}", "--storage", "zip"], "unknown storage 'zip': one of mcap, sqlite3"),
    ],
)
def test_cli_bad_input_exits_2(tmp_path, run, args, message):
    _, bag = run
    argv = [a.format(tmp=tmp_path, run=bag.parent) for a in args]
    res = CliRunner().invoke(main, argv)
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output


def test_a_corrupt_log_is_named(tmp_path):
    (tmp_path / "log.json").write_text("{not json")
    with pytest.raises(ExportError, match="not a readable flight log"):
        export_run(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.json"]


def test_missing_extra_gives_the_install_hint(tmp_path, monkeypatch, run):
    _, bag = run
    typestore.cache_clear()
    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)  # import fails
    try:
        with pytest.raises(MissingExtra, match=r"pip install 'cnmpc-gen\[rosbag\]'"):
            export_run(bag.parent, tmp_path / "b")
        res = CliRunner().invoke(main, ["export", str(bag.parent), "--out", str(tmp_path / "b")])
        assert res.exit_code == 2 and "pip install 'cnmpc-gen[rosbag]'" in res.output
        assert not (tmp_path / "b").exists()
    finally:
        typestore.cache_clear()


def test_nothing_half_written_on_failure(tmp_path, monkeypatch, run):
    """A failure mid-way leaves no bag, no temporary folder, and an older bag untouched."""
    log, _ = run
    real = rosbag.flight_messages

    def failing(log: SimLog, types: Any):
        for n, m in enumerate(real(log, types)):
            if n == 50:
                raise OSError(28, "No space left on device")
            yield m

    monkeypatch.setattr(rosbag, "flight_messages", failing)
    with pytest.raises(ExportError, match="No space left on device"):
        write_bag(log, tmp_path / "bag")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(rosbag, "flight_messages", real)
    write_bag(log, tmp_path / "bag")
    before = {p.name: p.stat().st_size for p in (tmp_path / "bag").iterdir()}
    monkeypatch.setattr(rosbag, "flight_messages", failing)
    with pytest.raises(ExportError):
        write_bag(log, tmp_path / "bag")
    assert [p.name for p in tmp_path.iterdir()] == ["bag"]
    assert {p.name: p.stat().st_size for p in (tmp_path / "bag").iterdir()} == before


def test_refuses_to_replace_what_is_not_a_bag(tmp_path, run):
    log, _ = run
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a rosbag2 folder"):
        write_bag(log, tmp_path / "keep")
    assert os.listdir(tmp_path / "keep") == ["notes.txt"]


def test_docs_list_every_topic_and_the_input_definition():
    text = (ROOT / "docs" / "simulation.md").read_text()
    section = text[text.index("## Open a flight in Foxglove or RViz") :]
    assert INPUT_MSG in section
    for topic in rosbag.topics(synthetic_log()):
        generic = topic[0].replace("/agent_0/", "/agent_<i>/")
        if "/agent_" not in topic[0] or "/agent_0/" in topic[0]:
            assert f"`{generic}`" in section, generic
