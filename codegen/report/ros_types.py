"""The ROS 2 conventions of an exported flight: the frame, the pose quaternion of the model's
roll and pitch, and the project's own input message (its one definition).

Pure NumPy: nothing here imports rosbags (codegen.report.rosbag registers :data:`INPUT_MSG`
with it). docs/simulation.md, "Open a flight in Foxglove or RViz", documents all three.
"""

from __future__ import annotations

import numpy as np

#: The frame every message is stamped in: the model's world frame as REP 103 axes (x forward,
#: y left, z up, right-handed), metres, not geo-referenced; yaw is zero (docs/model.md).
FRAME = "world"

#: The project's message for the input applied to one agent, u = [T, phi_ref, theta_ref].
INPUT_TYPE = "cnmpc_msgs/msg/Input"

#: Its definition (ROS 2 .msg syntax), registered with rosbags and written into every bag.
INPUT_MSG = """\
# The input a cnmpc-gen controller applied to one agent from header.stamp for one step Ts
# (docs/model.md: u = [T, phi_ref, theta_ref]; frame: world, REP 103, z up).
std_msgs/Header header
float64 thrust     # T: collective thrust per unit mass, m/s^2 (hover: g)
float64 roll_ref   # phi_ref: roll command, rad (positive accelerates towards -y)
float64 pitch_ref  # theta_ref: pitch command, rad (positive accelerates towards +x)
"""


def attitude_quaternion(phi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The unit quaternions (..., 4) as (x, y, z, w) of the model's attitude R = R_y(theta)
    R_x(phi) (docs/model.md: the thrust direction is its third column, so positive pitch
    accelerates towards +x and positive roll towards -y), yaw zero: q = q_y(theta) q_x(phi),

        w = cos(phi/2) cos(theta/2),   x = sin(phi/2) cos(theta/2),
        y = cos(phi/2) sin(theta/2),   z = -sin(phi/2) sin(theta/2),

    which is ROS's fixed-axis roll-pitch-yaw (tf2 ``setRPY(phi, theta, 0)``)."""
    h_phi = 0.5 * np.asarray(phi, dtype=float)
    h_theta = 0.5 * np.asarray(theta, dtype=float)
    cp, sp, ct, st = np.cos(h_phi), np.sin(h_phi), np.cos(h_theta), np.sin(h_theta)
    return np.stack([sp * ct, cp * st, -sp * st, cp * ct], axis=-1)
