"""A flight's log as ROS 2 messages, in time order: ``(topic, msgtype, stamp_ns, message)``.

The messages are rosbags' message classes (from a typestore holding the standard types and
:data:`codegen.report.ros_types.INPUT_TYPE`); every one is stamped with the flight's time
(t = 0 at the first state) in the frame :data:`~codegen.report.ros_types.FRAME`. The topics are
:func:`topics` (docs/simulation.md, "Open a flight in Foxglove or RViz"); writing them into a
bag is codegen.report.rosbag's job.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from codegen.report.ros_types import FRAME, INPUT_TYPE, attitude_quaternion
from codegen.runtime.client import CONVERGED, is_usable
from codegen.sim.log import SimLog

POSE = "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
MARKERS = "visualization_msgs/msg/MarkerArray"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"

#: The one status of every /diagnostics message.
SOLVER_STATUS = "cnmpc/solver"

#: A message as exported: topic, message type, stamp (ns of flight time), message object.
Message = tuple[str, str, int, Any]


def stamp_ns(t: float) -> int:
    """The flight time t (s) as an integer number of nanoseconds (every stamp's)."""
    return int(round(t * 1e9))


def agent_topic(i: int, name: str) -> str:
    """``/agent_<i>/<name>``."""
    return f"/agent_{i}/{name}"


def topics(log: SimLog) -> list[tuple[str, str]]:
    """(topic, message type) of every topic the export of `log` writes, in order."""
    out = [("/diagnostics", DIAGNOSTICS), ("/agents", MARKERS), ("/obstacles", MARKERS)]
    out.append(("/references", MARKERS))
    for i in range(log.agents):
        out.append((agent_topic(i, "pose"), POSE))
        if log.x_measured is not None:
            out.append((agent_topic(i, "pose_measured"), POSE))
        out.append((agent_topic(i, "input"), INPUT_TYPE))
        if log.predictions is not None:
            out.append((agent_topic(i, "plan"), PATH))
    return out


def status_level(status: str) -> int:
    """A step's diagnostic level: OK (0) Converged, WARN (1) another usable status
    (ConvergedUnreachable, Infeasible), ERROR (2) not usable (NotConverged*, NoAnswer)."""
    if status == CONVERGED:
        return 0
    return 1 if is_usable(status) else 2


def _float_text(v: float) -> str:
    """A float as diagnostic text that reads back exactly (``repr``; ``nan`` when not one)."""
    return "nan" if not math.isfinite(v) else repr(float(v))


class _Builder:
    """The message classes of one typestore and the constructors of the messages."""

    def __init__(self, types: dict[str, Any]):
        self.t = types
        self.time = types["builtin_interfaces/msg/Time"]
        self.header = types["std_msgs/msg/Header"]
        self.pose_stamped = types[POSE]
        self.pose = types["geometry_msgs/msg/Pose"]
        self.point = types["geometry_msgs/msg/Point"]
        self.quat = types["geometry_msgs/msg/Quaternion"]
        self.vec = types["geometry_msgs/msg/Vector3"]
        self.color = types["std_msgs/msg/ColorRGBA"]
        self.duration = types["builtin_interfaces/msg/Duration"]
        self.marker = types["visualization_msgs/msg/Marker"]
        self.identity = self.quat(x=0.0, y=0.0, z=0.0, w=1.0)
        empty = np.zeros(0, np.uint8)
        self.texture = types["sensor_msgs/msg/CompressedImage"](
            header=self.hdr(0), format="", data=empty
        )
        self.mesh_file = types["visualization_msgs/msg/MeshFile"](filename="", data=empty)

    def hdr(self, ns: int) -> Any:
        return self.header(stamp=self.time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=FRAME)

    def pose_of(self, xyz: np.ndarray, quat: np.ndarray | None = None) -> Any:
        q = self.identity
        if quat is not None:
            q = self.quat(x=float(quat[0]), y=float(quat[1]), z=float(quat[2]), w=float(quat[3]))
        pos = self.point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))
        return self.pose(position=pos, orientation=q)

    def mark(self, hdr: Any, ns: str, i: int, kind: int, **kw: Any) -> Any:
        """A Marker (ADD; ``delete=True``: DELETE of ns/i); kw: pose, scale, color, points."""
        m = self.marker
        delete = kw.pop("delete", False)
        zero = self.vec(x=0.0, y=0.0, z=0.0)
        return m(
            header=hdr,
            ns=ns,
            id=i,
            type=kind,
            action=m.DELETE if delete else m.ADD,
            pose=kw.get("pose", self.pose_of(np.zeros(3))),
            scale=kw.get("scale", zero),
            color=kw.get("color", self.color(r=0.0, g=0.0, b=0.0, a=0.0)),
            lifetime=self.duration(sec=0, nanosec=0),
            frame_locked=False,
            points=kw.get("points", []),
            colors=[],
            texture_resource="",
            texture=self.texture,
            uv_coordinates=[],
            text="",
            mesh_resource="",
            mesh_file=self.mesh_file,
            mesh_use_embedded_materials=False,
        )


def flight_messages(log: SimLog, types: dict[str, Any]) -> Iterator[Message]:
    """Every message of the export of `log`, in time order (`types`: a typestore's
    ``types`` with :data:`INPUT_TYPE` registered)."""
    b = _Builder(types)
    active = log.active_mask()
    obstacles = log.obstacle_rows()
    sep = (log.problem or {}).get("separation", {})
    sep_size = (float(sep.get("r_safety", 0.4)), float(sep.get("half_height", 1.0)))
    quats = attitude_quaternion(log.x[..., 6], log.x[..., 7])
    seen = log.x_measured
    seen_q = None if seen is None else attitude_quaternion(seen[..., 6], seen[..., 7])
    for k in range(log.x.shape[0]):
        ns = stamp_ns(float(log.t[k]))
        hdr = b.hdr(ns)
        for i in range(log.agents):
            if active[k, i]:
                yield (
                    agent_topic(i, "pose"),
                    POSE,
                    ns,
                    b.pose_stamped(header=hdr, pose=b.pose_of(log.x[k, i, :3], quats[k, i])),
                )
                if seen is not None and seen_q is not None:
                    yield (
                        agent_topic(i, "pose_measured"),
                        POSE,
                        ns,
                        b.pose_stamped(header=hdr, pose=b.pose_of(seen[k, i, :3], seen_q[k, i])),
                    )
        yield "/agents", MARKERS, ns, _agents(b, hdr, log.x[k], active[k], sep_size)
        yield "/obstacles", MARKERS, ns, _obstacles(b, hdr, obstacles[k])
        if k < log.steps:
            yield from _step(b, log, k, ns, hdr, active[k])


def _step(
    b: _Builder, log: SimLog, k: int, ns: int, hdr: Any, active: np.ndarray
) -> Iterator[Message]:
    """Step k's messages at t[k]: the inputs, the plans, the references, the diagnostics."""
    inp = b.t[INPUT_TYPE]
    for i in range(log.agents):
        if not active[i]:
            continue
        u = log.u[k, i]
        yield (
            agent_topic(i, "input"),
            INPUT_TYPE,
            ns,
            inp(header=hdr, thrust=float(u[0]), roll_ref=float(u[1]), pitch_ref=float(u[2])),
        )
        if log.predictions is not None and np.all(np.isfinite(log.predictions[k, :, i])):
            yield agent_topic(i, "plan"), PATH, ns, _plan(b, log, k, i, hdr)
    yield "/references", MARKERS, ns, _references(b, log, k, hdr, active)
    yield "/diagnostics", DIAGNOSTICS, ns, _diagnostics(b, log, k, hdr, active)


def _plan(b: _Builder, log: SimLog, k: int, i: int, hdr: Any) -> Any:
    """Agent i's plan of step k: its predicted positions j = 1..N, pose j stamped
    t[k] + j Ts (orientation identity: the plan logs positions only)."""
    ts = float(log.t[1] - log.t[0])
    t0 = float(log.t[k])
    poses = [
        b.pose_stamped(header=b.hdr(stamp_ns(t0 + (j + 1) * ts)), pose=b.pose_of(p))
        for j, p in enumerate(log.predictions[k, :, i])  # type: ignore[index]
    ]
    return b.t[PATH](header=hdr, poses=poses)


def _agents(
    b: _Builder, hdr: Any, x: np.ndarray, active: np.ndarray, size: tuple[float, float]
) -> Any:
    """Every agent's separation cylinder as the replay draws it (radius r_safety / 2,
    half-height half_height / 2: two overlap exactly when the pair is inside the separation
    cylinder) at its true position; DELETE while it is out of the swarm."""
    r, h = size
    color = b.color(r=0.2, g=0.4, b=0.9, a=0.5)
    scale = b.vec(x=r, y=r, z=h)
    cyl = b.marker.CYLINDER
    markers = [
        b.mark(hdr, "agents", i, cyl, pose=b.pose_of(x[i, :3]), scale=scale, color=color)
        if active[i]
        else b.mark(hdr, "agents", i, cyl, delete=True)
        for i in range(x.shape[0])
    ]
    return b.t[MARKERS](markers=markers)


def _obstacles(b: _Builder, hdr: Any, rows: np.ndarray) -> Any:
    """Every obstacle slot's cylinder at its TRUE row (ox, oy, oz, r, l, ...): centre
    (ox, oy, oz), diameter 2r, height l; DELETE for an empty slot (r = 0)."""
    color = b.color(r=0.5, g=0.5, b=0.5, a=0.6)
    cyl = b.marker.CYLINDER
    markers = []
    for s, row in enumerate(rows):
        if row[3] > 0:
            scale = b.vec(x=2 * float(row[3]), y=2 * float(row[3]), z=float(row[4]))
            pose = b.pose_of(row[:3])
            markers.append(b.mark(hdr, "obstacles", s, cyl, pose=pose, scale=scale, color=color))
        else:
            markers.append(b.mark(hdr, "obstacles", s, cyl, delete=True))
    return b.t[MARKERS](markers=markers)


def reference_points(log: SimLog, k: int) -> np.ndarray:
    """(Na, 3) the positions every agent tracked at step k: a trajectory build's window
    row 0 (the trajectory's point at t[k]), else the set-point x_ref[k] as sent."""
    if log.windows is not None:
        return np.asarray(log.windows[k, 0, :, :3], float)
    return np.asarray(log.x_ref[k, :, :3], float)


def _references(b: _Builder, log: SimLog, k: int, hdr: Any, active: np.ndarray) -> Any:
    """Step k's references: a sphere per agent at :func:`reference_points`, and for a
    trajectory build the window sent (a line strip of its N+1 rows); DELETE while out."""
    green = b.color(r=0.1, g=0.8, b=0.2, a=0.9)
    sphere, strip = b.marker.SPHERE, b.marker.LINE_STRIP
    dot = b.vec(x=0.1, y=0.1, z=0.1)
    line = b.vec(x=0.02, y=0.0, z=0.0)
    pts = reference_points(log, k)
    markers = []
    for i in range(log.agents):
        if not active[i]:
            markers.append(b.mark(hdr, "reference", i, sphere, delete=True))
            if log.windows is not None:
                markers.append(b.mark(hdr, "window", i, strip, delete=True))
            continue
        pose = b.pose_of(pts[i])
        markers.append(b.mark(hdr, "reference", i, sphere, pose=pose, scale=dot, color=green))
        if log.windows is not None:
            points = [
                b.point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                for p in log.windows[k, :, i, :3]
            ]
            markers.append(b.mark(hdr, "window", i, strip, scale=line, color=green, points=points))
    return b.t[MARKERS](markers=markers)


def diagnostic_values(log: SimLog, k: int, active: np.ndarray) -> dict[str, str]:
    """Step k's solver figures as the /diagnostics key-value pairs (floats exact: ``repr``)."""
    vals = {
        "solve_time_ms": _float_text(float(log.solve_time_ms[k])),
        "roundtrip_ms": _float_text(float(log.roundtrip_ms[k])),
        "outer_iterations": str(int(log.outer_iterations[k])),
        "inner_iterations": str(int(log.inner_iterations[k])),
        "f_inf": _float_text(float(log.f_inf[k])),
        "recovered": str(bool(log.recovered[k])).lower() if log.recovered else "false",
        "active_agents": str(int(np.count_nonzero(active))),
    }
    if log.grad_evaluations is not None:
        vals["grad_evaluations"] = str(int(log.grad_evaluations[k]))
    if log.max_depth is not None:
        vals["max_depth"] = _float_text(float(log.max_depth[k]))
    if log.num_violated is not None:
        vals["num_violated"] = str(int(log.num_violated[k]))
    return vals


def _diagnostics(b: _Builder, log: SimLog, k: int, hdr: Any, active: np.ndarray) -> Any:
    """Step k's solver status (level, exit status) and its figures."""
    kv = b.t["diagnostic_msgs/msg/KeyValue"]
    status = log.exit_status[k]
    st = b.t["diagnostic_msgs/msg/DiagnosticStatus"](
        level=status_level(status),
        name=SOLVER_STATUS,
        message=status,
        hardware_id="cnmpc",
        values=[kv(key=key, value=v) for key, v in diagnostic_values(log, k, active).items()],
    )
    return b.t[DIAGNOSTICS](header=hdr, status=[st])
