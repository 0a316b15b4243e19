"""Identify the prediction model's parameters from a flight log (docs/plant.md).

The model's forward-Euler step is linear in its parameters once the measured states and the
applied inputs are known, so each equation is an ordinary least-squares problem over all
transitions k -> k+1 (dt_k = t[k+1] - t[k]):

- roll:  (phi[k+1] - phi[k]) / dt = a phi_ref[k] + b phi[k],   tau_phi = -1/b, K_phi = -a/b
  (pitch alike with theta);
- x:     (vx[k+1] - vx[k]) / dt - cos(phi) sin(theta) T = -Ax vx[k]
  (y: ... + sin(phi) T = -Ay vy; z: ... - cos(phi) cos(theta) T + g = -Az vz).

An input that does not excite a parameter shows in the regression: a regressor without
variation, or a badly conditioned design matrix, or a large relative standard error. Each is
an :class:`codegen.errors.IdentificationError` naming the parameter; so are too few samples
and every problem with the data itself (:mod:`codegen.identify.samples`, naming the column
and row).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from codegen.errors import IdentificationError
from codegen.identify.samples import MIN_TRANSITIONS, Flight, read_csv, read_log
from codegen.spec.layout import STATE_NAMES
from codegen.spec.models import HorizonSpec, ModelSpec

PARAMETERS = ("tau_phi", "tau_theta", "K_phi", "K_theta", "Ax", "Ay", "Az")
COND_MAX = 1e6  # condition number of the column-scaled design matrix
REL_STD_MAX = 0.2  # largest relative standard error of an identified parameter
_EXCITATION = {"phi_ref": 1e-3, "theta_ref": 1e-3, "vx": 1e-2, "vy": 1e-2, "vz": 1e-2}


@dataclass
class Fit:
    """One parameter set and its quality on the transitions it was fitted to."""

    model: ModelSpec
    rmse: dict[str, float]  # one-step prediction RMSE per state (units of the state)
    r2: dict[str, float]  # R^2 of the predicted increments, per fitted equation
    std_error: dict[str, float]  # standard error of each parameter
    transitions: int


@dataclass
class IdentifiedModel:
    """The identified parameters: one set for all agents (``fit``) and, with ``per_agent``,
    one per agent; ``source`` names the log. :meth:`fragment` is the problem-file text."""

    fit: Fit
    agents: dict[int, Fit] | None
    source: str
    g: float
    flights: list[Flight] = field(repr=False, default_factory=list)

    @property
    def model(self) -> ModelSpec:
        return self.fit.model

    def fragment(self) -> str:
        """A problem-file fragment: the ``model:`` block with the identified values (and, with
        ``per_agent``, each agent's set as comments: a problem has one model)."""
        lines = [
            f"# identified by cnmpc-gen identify from {self.source}",
            f"# {self.fit.transitions} transitions; one-step RMSE "
            + ", ".join(f"{k} {v:.3g}" for k, v in self.fit.rmse.items()),
            "# R^2 " + ", ".join(f"{k} {v:.4f}" for k, v in self.fit.r2.items()),
            "model:",
            *_model_lines(self.fit.model, "  "),
        ]
        for agent, f in (self.agents or {}).items():
            lines.append(f"# agent {agent} alone ({f.transitions} transitions):")
            lines += _model_lines(f.model, "#   ")
        return "\n".join(lines) + "\n"

    def write(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(self.fragment())
        return p

    def report(self) -> str:
        """Fit quality as text lines (parameters with standard errors, RMSE, R^2)."""
        m, se = self.fit.model, self.fit.std_error
        vals = dict(
            zip(PARAMETERS, (m.tau_phi, m.tau_theta, m.K_phi, m.K_theta, *m.damping), strict=True)
        )
        out = ["parameter  value      std error"]
        out += [f"{k:<10} {vals[k]:<10.4g} {se[k]:.2g}" for k in PARAMETERS]
        out.append("one-step RMSE " + ", ".join(f"{k} {v:.3g}" for k, v in self.fit.rmse.items()))
        out.append("R^2 " + ", ".join(f"{k} {v:.4f}" for k, v in self.fit.r2.items()))
        return "\n".join(out)

    def figure(self, path: str | Path, agent: int | None = None, seconds: float = 10.0) -> Path:
        """Save predicted (one step ahead, identified model) against measured velocities and
        attitudes of one agent (default the first) over its first ``seconds``."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fl = next((f for f in self.flights if agent is None or f.agent == agent), None)
        if fl is None:
            raise IdentificationError(f"no agent {agent} in {self.source}")
        model = (self.agents or {}).get(fl.agent, self.fit).model
        pred = _predict(fl, model, self.g)
        n = max(2, int(np.searchsorted(fl.t, fl.t[0] + seconds)))
        names = ["vx", "vy", "vz", "phi", "theta"]
        fig, axes = plt.subplots(len(names), 1, figsize=(8, 9), sharex=True)
        for ax, name in zip(axes, names, strict=True):
            j = STATE_NAMES.index(name)
            ax.plot(fl.t[1:n], fl.next_states[: n - 1, j], "k-", lw=1, label="measured")
            ax.plot(fl.t[1:n], pred[: n - 1, j], "r--", lw=1, label="predicted (one step)")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(
            f"agent {fl.agent}: identified model, one step ahead (R^2 "
            + ", ".join(f"{k} {v:.3f}" for k, v in self.fit.r2.items())
            + ")",
            fontsize=8,
        )
        axes[-1].set_xlabel("t [s]")
        fig.tight_layout()
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
        plt.close(fig)
        return out


def _model_lines(m: ModelSpec, indent: str) -> list[str]:
    d = [round(v, 4) for v in m.damping]
    return [
        f"{indent}g: {m.g}",
        f"{indent}tau_phi: {m.tau_phi:.4f}",
        f"{indent}tau_theta: {m.tau_theta:.4f}",
        f"{indent}K_phi: {m.K_phi:.4f}",
        f"{indent}K_theta: {m.K_theta:.4f}",
        f"{indent}damping: [{d[0]}, {d[1]}, {d[2]}]",
    ]


# --------------------------------------------------------------------------- the fit


def _lstsq(
    y: np.ndarray, cols: dict[str, np.ndarray], params: dict[str, str]
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares y ~ X theta with excitation checks; (theta, cov, R^2). ``params`` maps a
    regressor column to the model parameter(s) it identifies, for the messages."""
    for name, c in cols.items():
        lim = _EXCITATION.get(name, 1e-3)
        if float(np.sqrt(np.mean(c**2))) < lim:
            raise IdentificationError(
                f"cannot identify {params[name]}: the log does not excite it ({name} stays "
                f"below {lim:g} in RMS); fly an excitation scenario (problems/excitation.yaml)"
            )
    X = np.column_stack(list(cols.values()))
    scale = np.linalg.norm(X, axis=0)
    sv = np.linalg.svd(X / scale, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if cond > COND_MAX:
        names = " and ".join(sorted({n for v in params.values() for n in v.split(" and ")}))
        raise IdentificationError(
            f"cannot identify {names}: the inputs do not excite them independently (condition "
            f"number {cond:.3g} of the regression); vary {', '.join(cols)} more"
        )
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    res = y - X @ theta
    dof = max(1, len(y) - X.shape[1])
    cov = np.linalg.inv(X.T @ X) * float(res @ res) / dof
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(res @ res) / ss_tot if ss_tot > 0 else math.nan
    return theta, cov, r2


def _stack(flights: list[Flight]) -> dict[str, np.ndarray]:
    """Transition arrays over all flights: x_k, x_{k+1}, u_k, dt_k."""
    xk = np.concatenate([f.x[:-1] for f in flights])
    xn = np.concatenate([f.next_states for f in flights])
    uk = np.concatenate([f.u[:-1] for f in flights])
    dt = np.concatenate([np.diff(f.t) for f in flights])
    return {"xk": xk, "xn": xn, "uk": uk, "dt": dt}


def _check_rel(name: str, value: float, se: float, what: str) -> None:
    if not math.isfinite(value) or value <= 0:
        raise IdentificationError(
            f"cannot identify {name}: the fit gives {value:.4g} (must be > 0); the log does "
            f"not excite {what} enough, or the model does not describe the vehicle"
        )
    if se / value > REL_STD_MAX:
        raise IdentificationError(
            f"cannot identify {name}: {value:.4g} +- {se:.2g} (relative standard error "
            f"{se / value:.0%} > {REL_STD_MAX:.0%}); the log does not excite {what} enough"
        )


def fit_flights(flights: list[Flight], g: float, label: str = "") -> Fit:
    """One parameter set from the transitions of ``flights``."""
    s = _stack(flights)
    n = len(s["dt"])
    if n < MIN_TRANSITIONS:
        raise IdentificationError(
            f"too few samples{label}: {n} transitions, need at least {MIN_TRANSITIONS}"
        )
    xk, xn, uk, dt = s["xk"], s["xn"], s["uk"], s["dt"]
    inc = (xn - xk) / dt[:, None]
    phi, theta, thrust = xk[:, 6], xk[:, 7], uk[:, 0]
    est: dict[str, float] = {}
    se: dict[str, float] = {}
    r2: dict[str, float] = {}
    for ang, ref, j, jr in (("phi", "phi_ref", 6, 1), ("theta", "theta_ref", 7, 2)):
        tau_n, k_n = f"tau_{ang}", f"K_{ang}"
        th, cov, r2[ang] = _lstsq(
            inc[:, j], {ref: uk[:, jr], ang: xk[:, j]}, {ref: f"{k_n} and {tau_n}", ang: tau_n}
        )
        a, b = th
        tau, gain = -1.0 / b, -a / b
        # delta method: d tau = db / b^2; d K = (-da b + a db) / b^2
        se_tau = math.sqrt(cov[1, 1]) / b**2
        jac = np.array([-1.0 / b, a / b**2])
        se_k = math.sqrt(float(jac @ cov @ jac))
        _check_rel(tau_n, tau, se_tau, ref)
        _check_rel(k_n, gain, se_k, ref)
        est[tau_n], est[k_n], se[tau_n], se[k_n] = tau, gain, se_tau, se_k
    thrust_dir = np.stack(
        [
            np.cos(phi) * np.sin(theta) * thrust,
            -np.sin(phi) * thrust,
            np.cos(phi) * np.cos(theta) * thrust - g,
        ],
        axis=1,
    )
    for axis, (name, vname) in enumerate((("Ax", "vx"), ("Ay", "vy"), ("Az", "vz"))):
        j = 3 + axis
        y = inc[:, j] - thrust_dir[:, axis]
        th, cov, _ = _lstsq(y, {vname: -xk[:, j]}, {vname: f"damping {name}"})
        est[name], se[name] = float(th[0]), math.sqrt(cov[0, 0])
        if est[name] < 0 and est[name] + 3 * se[name] < 0:
            raise IdentificationError(
                f"cannot identify damping {name}: the fit gives {est[name]:.4g} (must be >= 0);"
                f" the model does not describe the vehicle's {vname}"
            )
        est[name] = max(est[name], 0.0)
        ss_tot = float(np.sum((inc[:, j] - inc[:, j].mean()) ** 2))
        resid = inc[:, j] - thrust_dir[:, axis] + est[name] * xk[:, j]
        r2[vname] = 1.0 - float(resid @ resid) / ss_tot if ss_tot > 0 else math.nan
    model = ModelSpec(
        g=g,
        tau_phi=est["tau_phi"],
        tau_theta=est["tau_theta"],
        K_phi=est["K_phi"],
        K_theta=est["K_theta"],
        damping=(est["Ax"], est["Ay"], est["Az"]),
    )
    pred = np.concatenate([_predict(f, model, g) for f in flights])
    rmse = {
        name: float(np.sqrt(np.mean((pred[:, j] - xn[:, j]) ** 2)))
        for j, name in enumerate(STATE_NAMES)
    }
    order = ("vx", "vy", "vz", "phi", "theta")
    return Fit(model, rmse, {k: r2[k] for k in order}, se, n)


def _predict(fl: Flight, m: ModelSpec, g: float) -> np.ndarray:
    """One-step predictions x_{k+1} (K, 8) of the model from the measured x_k and u_k."""
    from codegen.symbolic.dynamics import continuous_np

    dt = np.diff(fl.t)[:, None]
    return fl.x[:-1] + dt * continuous_np(fl.x[:-1], fl.u[:-1], m.replace(g=g))


ULOG_SUFFIXES = (".ulg", ".ulog")


def identify(
    log_or_csv: str | Path | Sequence[str | Path],
    per_agent: bool = False,
    g: float | None = None,
    *,
    ts: float | None = None,
    hover_thrust: float | None = None,
) -> IdentifiedModel:
    """Fit tau_phi, tau_theta, K_phi, K_theta and damping [Ax, Ay, Az] to a flight log: a CSV
    with header :data:`COLUMNS`, a simulation's log.json (or its folder), or one or more PX4
    ULogs (``.ulg``, one vehicle each: file i is agent i; :mod:`codegen.identify.ulog`),
    resampled every ``ts`` s (default the horizon's 0.05) with ``hover_thrust`` (default
    the log's). ``per_agent``: also one set per agent. ``g``: gravity (default: the log's,
    else 9.82; not fitted). IdentificationError when the log is unusable or does not excite
    a parameter."""
    if isinstance(log_or_csv, str | Path):
        paths = [Path(log_or_csv)]
    else:
        paths = [Path(p) for p in log_or_csv]
    if not paths:
        raise IdentificationError("no log given")
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such log")
    ulogs = [p.suffix.lower() in ULOG_SUFFIXES for p in paths]
    if any(ulogs):
        if not all(ulogs):
            others = ", ".join(str(p) for p, u in zip(paths, ulogs, strict=True) if not u)
            raise IdentificationError(
                f"{others}: several logs must all be ULogs (.ulg); give a CSV or log.json alone"
            )
        from codegen.identify.ulog import read_ulogs

        g = ModelSpec().g if g is None else float(g)
        step = HorizonSpec().ts if ts is None else float(ts)
        if not step > 0:
            raise IdentificationError(f"--ts must be > 0 s, got {step:g}")
        flights = read_ulogs(paths, step, g, hover_thrust)
    elif len(paths) > 1:
        raise IdentificationError("one CSV or log.json at a time (several logs: ULogs only)")
    elif paths[0].is_dir() or paths[0].suffix.lower() == ".json":
        flights, g_log = read_log(paths[0])
        g = g_log if g is None else float(g)
    else:
        flights = read_csv(paths[0])
        g = ModelSpec().g if g is None else float(g)
    fit = fit_flights(flights, g)
    agents = None
    if per_agent:
        by_agent: dict[int, list[Flight]] = {}
        for f in flights:
            by_agent.setdefault(f.agent, []).append(f)
        agents = {a: fit_flights(fs, g, f" for agent {a}") for a, fs in sorted(by_agent.items())}
    return IdentifiedModel(fit, agents, ", ".join(map(str, paths)), g, flights)


def as_dict(m: IdentifiedModel) -> dict[str, Any]:
    """JSON-ready summary (parameters, standard errors, RMSE, R^2)."""
    return {
        "model": m.model.to_dict(),
        "std_error": m.fit.std_error,
        "rmse": m.fit.rmse,
        "r2": m.fit.r2,
        "transitions": m.fit.transitions,
        "agents": None
        if m.agents is None
        else {str(a): f.model.to_dict() for a, f in m.agents.items()},
    }


__all__ = ["PARAMETERS", "Fit", "IdentifiedModel", "as_dict", "fit_flights", "identify"]
