"""Cross-field checks: what one key cannot say alone (min < max, the reference schedule,
a scenario family generating its keys), run per section once its keys are parsed.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from typing import Any

from codegen.spec import scenarios as _families
from codegen.spec.loader.keys import last
from codegen.spec.loader.nodes import Ctx, Node, fmt, is_null
from codegen.spec.models import GeneratorSpec, ReferenceChange

Check = Callable[[dict[str, Any], dict[str, Node], str, Ctx], bool]
_HOLDS: dict[str, Callable[[Any, Any], bool]] = {"<": operator.lt, ">=": operator.ge}


def _ordered(side: str, op: str) -> Check:
    """A check that ``side[k] op other[k]`` for each k of the ``min`` and ``max`` vectors of a
    section (``side``: "min" or "max"), blamed on ``side`` (on the other key if only it was
    given)."""
    other = "max" if side == "min" else "min"
    holds = _HOLDS[op]

    def check(values: dict[str, Any], entries: dict[str, Node], path: str, ctx: Ctx) -> bool:
        mine, theirs = values.get(side), values.get(other)
        if mine is None or theirs is None:
            return True
        ok = True
        blame = entries.get(side) or entries.get(other)
        for k, (a, b) in enumerate(zip(mine, theirs, strict=True)):
            if not holds(a, b) and blame is not None:
                message = f"must be {op} {path}.{other}[{k}] ({fmt(b)}), got {fmt(a)}"
                ctx.add(blame, f"{path}.{side}[{k}]", message)
                ok = False
        return ok

    return check


def _number(node: Node | None) -> float | None:
    """The value of a numeric scalar node, else None (no issue recorded)."""
    if node is not None and node.kind == "scalar" and node.tag in ("int", "float"):
        return float(node.value)
    return None


def _check_scenario(values: dict[str, Any], entries: dict[str, Node], path: str, ctx: Ctx) -> bool:
    """Cross-key checks; they read the nodes, so they run even if some entries are invalid."""
    ok = True
    obs = entries.get("obstacles")
    n_obs = len(obs.value) if obs is not None and obs.kind == "seq" else 0
    if obs is not None and ctx.capacity is not None and n_obs > ctx.capacity:
        ctx.add(
            obs, f"{path}.obstacles", f"{n_obs} obstacles but obstacles.capacity is {ctx.capacity}"
        )
        ok = False
    refs = entries.get("references")
    if refs is not None and refs.kind == "seq":
        prev: float | None = None
        for i, el in enumerate(refs.value):
            at_node = el.value.get("at") if el.kind == "map" else None
            at = _number(at_node)
            if at is None or at_node is None:
                continue
            if i == 0 and at != 0:
                ctx.add(
                    at_node,
                    f"{path}.references[0].at",
                    f"the first reference change must be at 0, got {fmt(at)}",
                )
                ok = False
            if prev is not None and at <= prev:
                ctx.add(
                    at_node,
                    f"{path}.references[{i}].at",
                    f"must be later than the previous change (at {fmt(prev)}), got {fmt(at)}",
                )
                ok = False
            prev = at
    start = values.get("start")
    if start:
        seen: dict[tuple[float, ...], int] = {}
        for i, p in enumerate(start):
            if p in seen:
                ctx.add(
                    entries["start"],
                    f"{path}.start",
                    f"agents {seen[p]} and {i} start at the same position {list(p)}",
                )
                ok = False
            seen.setdefault(p, i)
    ok = _check_trajectory_count(entries, path, ctx) and ok
    ok = _check_events(entries, path, ctx) and ok
    if names_generator(entries):
        ok = _generate(values, entries, path, ctx) and ok
    return ok


def _check_trajectory_count(entries: dict[str, Node], path: str, ctx: Ctx) -> bool:
    """``trajectories``: none, or exactly one per agent."""
    node = entries.get("trajectories")
    if node is None or node.kind != "seq" or ctx.agents is None:
        return True
    n = len(node.value)
    if n in (0, ctx.agents):
        return True
    ctx.add(
        node,
        f"{path}.trajectories",
        f"{n} trajectories for {ctx.agents} agents: give none or exactly one per agent",
    )
    return False


def _check_events(entries: dict[str, Node], path: str, ctx: Ctx) -> bool:
    """``events``: in time order, each naming an agent of the swarm that can do it (all start
    active: only an active agent can leave, only one that is out can join)."""
    node = entries.get("events")
    if node is None or node.kind != "seq":
        return True
    ok, prev, prev_raw = True, None, ""
    out: set[int] = set()
    for i, el in enumerate(node.value):
        if el.kind != "map":
            continue
        at = el.value.get("t")
        t = _number(at)
        if t is not None and at is not None:
            if prev is not None and t < prev:
                message = f"events must be in time order: {at.raw} comes after {prev_raw}"
                ctx.add(at, f"{path}.events[{i}].t", message)
                ok = False
            prev, prev_raw = t, at.raw
        a_node, act_node = el.value.get("agent"), el.value.get("action")
        agent = _number(a_node) if a_node is not None and a_node.tag == "int" else None
        action = act_node.value if act_node is not None and act_node.kind == "scalar" else None
        if agent is None or a_node is None:
            continue
        a = int(agent)
        if ctx.agents is not None and a >= ctx.agents:
            message = (
                f"agent {a} does not exist: there are {ctx.agents} agents (0..{ctx.agents - 1})"
            )
            ctx.add(a_node, f"{path}.events[{i}].agent", message)
            ok = False
            continue
        if act_node is None or action not in ("leave", "join"):
            continue
        if (action == "leave") == (a in out):
            state = "it is already out" if a in out else "it is in the swarm (all start active)"
            ctx.add(act_node, f"{path}.events[{i}].action", f"agent {a} cannot {action}: {state}")
            ok = False
        elif action == "leave":
            out.add(a)
        else:
            out.discard(a)
    return ok


def _check_trajectory(
    values: dict[str, Any], entries: dict[str, Node], path: str, ctx: Ctx
) -> bool:
    """One trajectory: ``direction`` 1 or -1; a ``waypoints`` one needs rows, their times
    strictly increasing from a t0 >= 0."""
    ok = True
    if values.get("direction") == 0:
        ctx.add(entries["direction"], f"{path}.direction", "must be 1 or -1, got 0")
        ok = False
    wp = entries.get("waypoints")
    if values.get("kind") != "waypoints":
        return ok
    rows = wp.value if wp is not None and wp.kind == "seq" else []
    if wp is None or (wp.kind == "seq" and not rows):
        where = wp if wp is not None else entries["kind"]
        ctx.add(where, f"{path}.waypoints", "kind waypoints needs at least one [t, x, y, z] row")
        return False
    prev: float | None = None
    prev_raw = ""
    for j, row in enumerate(rows):
        t_node = row.value[0] if row.kind == "seq" and row.value else None
        t = _number(t_node)
        if t is None or t_node is None:
            continue
        if j == 0 and t < 0:
            ctx.add(t_node, f"{path}.waypoints[0][0]", f"must be >= 0, got {t_node.raw}")
            ok = False
        if prev is not None and t <= prev:
            message = f"waypoint times must increase strictly: {t_node.raw} after {prev_raw}"
            ctx.add(t_node, f"{path}.waypoints[{j}][0]", message)
            ok = False
        prev, prev_raw = t, t_node.raw
    return ok


GENERATED = ("duration", "start", "references", "obstacles")  # what a scenario family fills


def names_generator(entries: dict[str, Node]) -> bool:
    """Whether a scenario mapping's ``generator.family`` is given and not null."""
    gen = entries.get("generator")
    fam = gen.value.get("family") if gen is not None and gen.kind == "map" else None
    return fam is not None and not is_null(fam)


def _node_at(node: Node, keys: Sequence[str]) -> Node:
    """The deepest node along ``keys`` below ``node`` (to blame a generator knob's line)."""
    for key in keys:
        if node.kind != "map" or key not in node.value:
            break
        node = node.value[key]
    return node


def _generate(values: dict[str, Any], entries: dict[str, Node], path: str, ctx: Ctx) -> bool:
    """Fill the generated keys of a scenario from its family; given ones must match them."""
    gen = values.get("generator")
    needed = (ctx.agents, ctx.separation, ctx.obstacles)
    if not isinstance(gen, GeneratorSpec) or gen.family is None or None in needed:
        return False  # the reason has been reported where the value is
    try:
        lay = _families.layout(gen, *needed)  # type: ignore[arg-type]
    except _families.ScenarioError as e:
        keys = e.key.split(".")
        ctx.add(_node_at(entries["generator"], keys[1:]), f"{path}.{e.key}", e.message)
        return False
    made: dict[str, Any] = {
        "duration": lay.duration,
        "start": lay.start,
        "references": (ReferenceChange(0.0, lay.targets),),
        "obstacles": lay.cylinders,
    }
    if lay.trajectories:
        made["trajectories"] = lay.trajectories
    ok = True
    for key, value in made.items():
        if key not in entries:
            values[key] = value
        elif key in values and values[key] != value:
            ctx.add(
                entries[key],
                f"{path}.{key}",
                f"is generated by scenario.generator "
                f"({gen.name}); leave it out, or set scenario.generator.family: null to "
                "give it explicitly",
            )
            ok = False
    if values.get("description") is None:
        values["description"] = lay.description
    return ok


def _check_family(values: dict[str, Any], entries: dict[str, Node], path: str, ctx: Ctx) -> bool:
    """A family's knobs alone: every [min, max] range ordered."""
    issues = _families.knob_issues(last(path), values)
    for key, message in issues:
        ctx.add(entries[key], f"{path}.{key}", message)
    return not issues


def _check_separation(
    values: dict[str, Any], entries: dict[str, Node], path: str, ctx: Ctx
) -> bool:
    """Soft margins and adaptive margins are two designs of the same margins: one at most."""
    if values.get("soft_weight") is None or values.get("recovery") is None:
        return True
    ctx.add(
        entries["recovery"],
        f"{path}.recovery",
        f"adaptive margins cannot be combined with soft margins ({path}.soft_weight);"
        " set one of them to null",
    )
    return False


CHECKS: dict[str, Check] = {
    "inputs": _ordered("min", "<"),
    "separation": _check_separation,
    "scenario.plant.wind": _ordered("max", ">="),
    "scenario": _check_scenario,
    "scenario.trajectories[]": _check_trajectory,
    "scenario.generator.random": _check_family,
    "scenario.generator.swap": _check_family,
    "scenario.generator.intruder": _check_family,
    "scenario.generator.track": _check_family,
}
