"""Reproduces docs/quality.md, "One build, many swarms": `random:SEED` at Na 4 flown by a 4-agent
crate and by a 9-agent crate whose other five slots leave at t = 0 (slots 0-3, and 0, 3, 5, 8),
then the same 9-agent flights with slot 3 leaving at 3 s and rejoining at 6 s where it left.

    cnmpc-gen build problems/random.yaml --set agents=4 --out runs/r4
    cnmpc-gen build problems/random.yaml --set agents=9 --out runs/r9
    python docs/one_build_many_swarms.py runs/r4 runs/r9 3000 20

No solver time limit; figures in NumPy from the logs (active slots only); the plant draws noise
for the agents in the swarm only, so each pair flies the same noise (docs/simulation.md).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from codegen.sim.loop import simulate
from codegen.spec.loader import load_problem
from codegen.spec.models import EventSpec, ProblemSpec, ReferenceChange
from codegen.spec.scenario_lookup import resolve_scenario
from codegen.verify import metrics

USABLE = ("Converged", "ConvergedUnreachable", "Infeasible")


def figures(log, slots: list[int], spec: ProblemSpec) -> dict:
    """Safety, tail error (last 2 s, against the last set-point), statuses and work."""
    sc = spec.scenario
    x = np.asarray(log.x)[:, slots, :3]
    ref = np.asarray(sc.references[-1].positions)[slots]
    tail = int(round(2.0 / spec.horizon.ts))
    g = np.asarray(log.grad_evaluations, float)
    return {
        "separation_m": metrics.separation_shortfall(
            x, spec.separation.r_safety, spec.separation.half_height
        ),
        "penetration_m": metrics.obstacle_penetration(x, [c.as_param() for c in sc.obstacles]),
        "tail_error_m": float(np.mean(np.linalg.norm(x[-tail:] - ref[None], axis=-1))),
        "not_converged_steps": sum(s not in USABLE for s in log.exit_status),
        "grads_mean": float(g.mean()),
        "grads_max": float(g.max()),
        "solve_ms_mean": float(np.mean(log.solve_time_ms)),
    }


def in_nine(spec4: ProblemSpec, slots: list[int], extra: tuple[EventSpec, ...] = ()):
    """The 4-agent scenario in `slots` of nine; the other slots leave at t = 0 (far away)."""
    sc = spec4.scenario
    far = [(50.0 + 5 * k, 50.0, 1.0) for k in range(9)]

    def spread(points):
        out = list(far)
        for a, s in enumerate(slots):
            out[s] = points[a]
        return tuple(out)

    refs = tuple(ReferenceChange(c.at, spread(c.positions)) for c in sc.references)
    leave = [EventSpec(0.0, s, "leave") for s in range(9) if s not in slots]
    events = tuple(sorted([*leave, *extra], key=lambda e: e.t))
    scen = sc.replace(start=spread(sc.start), references=refs, events=events)
    return spec4.replace(agents=9, scenario=scen)


def main(crate4: str, crate9: str, seed0: int, count: int) -> None:
    base = load_problem("problems/random.yaml").replace(solver__max_time_ms=None, agents=4)
    rejoin = (EventSpec(3.0, 3, "leave"), EventSpec(6.0, 3, "join"))
    cases = {
        "4-agent build": ([0, 1, 2, 3], None, ()),
        "9-agent build, slots 0-3": ([0, 1, 2, 3], crate9, ()),
        "9-agent build, slots 0 3 5 8": ([0, 3, 5, 8], crate9, ()),
        "9-agent build, slot 3 leaves and rejoins": ([0, 3, 5, 8], crate9, rejoin),
    }
    rows: dict[str, list[dict]] = {name: [] for name in cases}
    for seed in range(seed0, seed0 + count):
        spec4 = resolve_scenario(f"random:{seed}", base)
        for name, (slots, crate, extra) in cases.items():
            spec = spec4 if crate is None else in_nine(spec4, slots, extra)
            log = simulate(spec, crate or crate4, solver="inproc")
            rows[name].append(figures(log, slots, spec))
    for name, rs in rows.items():
        col = {k: np.array([r[k] for r in rs]) for k in rs[0]}
        print(
            json.dumps(
                {
                    "case": name,
                    "flights": len(rs),
                    "separation_max_m": col["separation_m"].max(),
                    "penetration_max_m": col["penetration_m"].max(),
                    "tail_error_mean_m": col["tail_error_m"].mean(),
                    "tail_error_range_m": [col["tail_error_m"].min(), col["tail_error_m"].max()],
                    "not_converged_steps": int(col["not_converged_steps"].sum()),
                    "grads_mean": col["grads_mean"].mean(),
                    "grads_max": col["grads_max"].max(),
                    "solve_ms_mean": col["solve_ms_mean"].mean(),
                }
            )
        )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
