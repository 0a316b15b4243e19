"""The disturbance observer in Python loops (docs/model.md, "Offset-free tracking").

:class:`DisturbanceEstimator` evaluates the `observer` kernel, the CasADi Function the crate
compiles into its :rust:`Estimator` and ``cnmpc_estimate`` (C ABI), so the simulator, Python
controllers and embedded loops run one filter. Its settings come from the problem file's
``estimator`` section.

    est = DisturbanceEstimator(spec)
    d = est.update(x_prev, u_applied, x_measured)  # (Na, 3), then Layout.pack_p(..., d)
"""

from __future__ import annotations

import numpy as np

from codegen.spec.layout import ND, NU, NX
from codegen.spec.models import ProblemSpec
from codegen.symbolic.kernels import observer_function

__all__ = ["DisturbanceEstimator"]


class DisturbanceEstimator:
    """Per-agent acceleration offset estimate d (Na, 3), its variance and last innovation."""

    def __init__(self, spec: ProblemSpec):
        self.agents = spec.agents
        self._initial_variance = spec.estimator.initial_std**2
        self._fn = observer_function(spec).map(self.agents)
        self.reset()

    def reset(self) -> None:
        """Back to d = 0 and the initial variance."""
        self.disturbance = np.zeros((self.agents, ND))
        self.variance = np.full((self.agents, ND), self._initial_variance)
        self.innovation = np.zeros((self.agents, ND))

    def reset_agent(self, agent: int) -> None:
        """Agent ``agent`` alone back to d = 0 and the initial variance (it joined the swarm,
        or is out of it); the others keep their estimates."""
        if not 0 <= agent < self.agents:
            raise ValueError(f"agent: expected 0..{self.agents - 1}, got {agent}")
        self.disturbance[agent] = 0.0
        self.variance[agent] = self._initial_variance
        self.innovation[agent] = 0.0

    def update(self, x_prev: np.ndarray, u: np.ndarray, x_meas: np.ndarray) -> np.ndarray:
        """One update from the previous measured state (Na, 8), the input applied since
        (Na, 3) and the state measured now (Na, 8); returns a copy of the new estimate.
        Raises ValueError naming the argument on a wrong shape or a non-finite value (and
        changes nothing)."""
        args = {"x_prev": (x_prev, NX), "u": (u, NU), "x_meas": (x_meas, NX)}
        arrays = {}
        for name, (value, width) in args.items():
            a = np.asarray(value, dtype=float)
            if a.shape != (self.agents, width):
                raise ValueError(f"{name}: expected shape {(self.agents, width)}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                where = np.argwhere(~np.isfinite(a))[0].tolist()
                raise ValueError(f"{name}: not finite at [agent, component] {where}")
            arrays[name] = a
        d, var, inn = self._fn(
            arrays["x_prev"].T,
            arrays["u"].T,
            arrays["x_meas"].T,
            self.disturbance.T,
            self.variance.T,
        )
        self.disturbance = np.asarray(d, dtype=float).T.copy()
        self.variance = np.asarray(var, dtype=float).T.copy()
        self.innovation = np.asarray(inn, dtype=float).T.copy()
        return self.disturbance.copy()
