"""Draws docs/img/px4_conventions.png, the conventions of `cnmpc-gen identify FLIGHT.ulg`
(docs/plant.md, "From a PX4 flight to a problem file"):

    python docs/px4_conventions_figure.py

(a) frames seen from above: NED, the fixed frame of the positions, the heading frame of
sample k into which the velocities at k and k+1 are turned; (b) the attitude signs seen from
behind and from the side; (c) the time base: states interpolated, inputs held.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

OUT = Path(__file__).parent / "img" / "px4_conventions.png"


def _arrow(ax, x0, y0, dx, dy, color, text, at=None, **kw):
    """An arrow from (x0, y0) by (dx, dy), labelled at ``at`` (default just past its tip)."""
    ax.annotate(
        "",
        xy=(x0 + dx, y0 + dy),
        xytext=(x0, y0),
        arrowprops={"arrowstyle": "->", "color": color, "lw": kw.pop("lw", 1.6)},
    )
    tx, ty = at if at is not None else (x0 + 1.15 * dx, y0 + 1.15 * dy)
    ax.text(tx, ty, text, color=color, ha="center", va="center", **kw)


def frames(ax) -> None:
    """Top view, north up the page: NED x (north) y (east); model fixed x north, y west;
    heading frame of sample k at NED yaw psi (clockwise from north)."""
    _arrow(ax, 0, 0, 0, 1, "0.4", "N = x_NED\n= x fixed", at=(-0.35, 1.3), fontsize=7)
    _arrow(ax, 0, 0, 1, 0, "0.4", "E = y_NED", at=(1.5, 0), fontsize=7)
    _arrow(ax, 0, 0, -1, 0, "k", "y fixed\n(west)", at=(-1.5, 0), fontsize=7)
    psi = math.radians(35)
    fwd = np.array([math.sin(psi), math.cos(psi)])  # page coordinates (east, north)
    left = np.array([-math.cos(psi), math.sin(psi)])
    _arrow(ax, 0, 0, *(1.3 * fwd), "C0", "x heading k\n(forward)", at=(1.25, 1.35), fontsize=7)
    _arrow(ax, 0, 0, *(1.0 * left), "C0", "y heading k\n(left)", fontsize=7)
    ax.add_patch(
        matplotlib.patches.Arc((0, 0), 0.9, 0.9, theta1=90 - 35, theta2=90, color="C0", lw=1)
    )
    ax.text(0.32, 0.42, "yaw ψ_k", color="C0", fontsize=7)
    for v, lab, c in (((0.9, 1.5), "v_k", "C3"), ((1.4, 1.1), "v_k+1", "C1")):
        _arrow(ax, 1.5, -1.6, v[0] * 0.6, v[1] * 0.6, c, lab, fontsize=7)
    ax.text(
        0.0,
        -2.25,
        "both turned by ψ_k:\nv_k+1 in the frame of sample k\nz = -z_NED (up); positions fixed",
        fontsize=7,
        ha="center",
    )
    ax.set_title("(a) frames, seen from above", fontsize=9)
    ax.set_xlim(-2.1, 2.6)
    ax.set_ylim(-2.8, 2.1)


def attitude(ax) -> None:
    """Side view (pitch) and rear view (roll): thrust along -z_FRD tilts with the body."""
    for x0, ang, title, pos in (
        (-1.3, -0.35, "from the left:\npitch_FRD < 0 (nose down)\nθ = -pitch > 0", "+x"),
        (1.3, 0.35, "from behind:\nroll_FRD > 0 (right down)\nφ = roll > 0", "-y (right)"),
    ):
        c, s = math.cos(ang), math.sin(ang)
        arm = np.array([[-0.6 * c, 0.6 * s], [0.6 * c, -0.6 * s]])  # body line on the page
        if x0 < 0:  # side view: forward to the right, nose down = right end lower
            arm = np.array([[-0.6 * c, -0.6 * s], [0.6 * c, 0.6 * s]])
        ax.plot(arm[:, 0] + x0, arm[:, 1], "k-", lw=3)
        tilt = np.array([math.sin(abs(ang)), math.cos(ang)])  # both tilt to the page's right
        _arrow(ax, x0, 0, *(1.0 * tilt), "C3", "thrust", fontsize=7)
        label = f"accelerates towards {pos}"
        _arrow(ax, x0 - 0.35, -0.9, 0.7, 0, "C2", label, at=(x0, -1.15), fontsize=7)
        ax.text(x0, 1.55, title, ha="center", fontsize=7)
    ax.text(
        0,
        -1.75,
        "attitude (q) and setpoint (q_d) alike\nT = g |thrust_body[2]| / hover_thrust",
        ha="center",
        fontsize=7,
    )
    ax.set_title("(b) attitude and thrust", fontsize=9)
    ax.set_xlim(-2.6, 2.6)
    ax.set_ylim(-2.0, 2.3)


def time_base(ax) -> None:
    """Topic samples at their own rates; the grid every Ts; states interpolated, the
    setpoint held from its last sample."""
    rng = np.random.default_rng(1)
    t_att = np.sort(np.arange(0, 0.3, 0.011) + rng.uniform(0, 0.003, 28))
    v = np.sin(12 * t_att)
    t_sp = np.arange(0, 0.3, 0.033)
    sp = np.round(np.sin(9 * t_sp + 1), 1) * 0.8
    grid = np.arange(0, 0.3, 0.05)
    ax.plot(t_att, v, ".", color="0.5", ms=4, label="state topic samples")
    ax.plot(grid, np.interp(grid, t_att, v), "o", color="C0", ms=5, label="state at grid (interp.)")
    ax.step(t_sp, sp - 2.2, where="post", color="0.5", lw=1, label="setpoint samples (held)")
    k = np.searchsorted(t_sp, grid, side="right") - 1
    ax.step(grid, sp[k] - 2.2, where="post", color="C1", lw=1.5, label="input at grid, held to k+1")
    for g in grid:
        ax.axvline(g, color="C0", lw=0.5, alpha=0.4)
    ax.set_xlabel("t [s]  (grid every Ts = horizon.ts or --ts)", fontsize=7)
    ax.set_yticks([])
    ax.legend(fontsize=6, loc="upper right")
    ax.set_title("(c) one time base", fontsize=9)
    ax.set_ylim(-3.4, 2.2)


def main() -> Path:
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.2))
    frames(axes[0])
    attitude(axes[1])
    time_base(axes[2])
    for ax in axes[:2]:
        ax.set_aspect("equal")
        ax.axis("off")
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    plt.close(fig)
    return OUT


if __name__ == "__main__":
    main()
