"""The public loaders: problem and scenario files, text and plain data to validated specs."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from codegen.spec.loader.build import build_problem, build_section
from codegen.spec.loader.nodes import BAD, Ctx, Node, compose, from_python
from codegen.spec.loader.overrides import splice_overrides
from codegen.spec.models import ProblemSpec, ScenarioSpec


def _read(path: str | Path, ctx: Ctx) -> str | None:
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        ctx.add((str(path), (0, 0)), "", f"cannot read the file: {getattr(e, 'strerror', e)}")
        return None


def _load(
    text: str | None,
    filename: str,
    overrides: Sequence[str],
    scenario: tuple[str | None, str] | None,
    ctx: Ctx,
) -> ProblemSpec:
    root = BAD if text is None else compose(text, filename, 0, ctx)
    if scenario is not None:
        stext, sname = scenario
        snode = BAD if stext is None else compose(stext, sname, 1, ctx, path="scenario")
        snode = _unwrap_scenario(snode)
        if isinstance(root, Node) and root.kind == "map" and snode is not BAD:
            if snode is None:
                ctx.add((f"{sname}:1", (1, 1)), "scenario", "the scenario file is empty")
            else:
                snode.loc, snode.order = f"{sname}:1", (1, 1)
                root.value["scenario"] = snode
        elif root is None and isinstance(snode, Node):
            root = Node("map", {"scenario": snode}, f"{filename}:1", (0, 1))
    root = splice_overrides(root, overrides, ctx)
    spec = build_problem(root, filename, ctx)
    ctx.raise_if_any()
    return spec


def _unwrap_scenario(node: Any) -> Any:
    """Accept a scenario file written as ``scenario: {...}`` as well as the bare mapping."""
    if isinstance(node, Node) and node.kind == "map" and list(node.value) == ["scenario"]:
        return node.value["scenario"]
    return node


def load_problem_text(
    text: str, filename: str = "<string>", overrides: Sequence[str] = ()
) -> ProblemSpec:
    """Validate problem-file text; ``filename`` is used in the issue locations."""
    return _load(text, filename, overrides, None, Ctx())


def load_problem(
    path: str | Path, overrides: Sequence[str] = (), scenario: str | Path | None = None
) -> ProblemSpec:
    """Load and validate a problem file, then apply ``--set`` overrides.

    ``scenario``: a scenario file (``--scenario``) replacing the file's ``scenario`` section
    before the overrides are applied (so ``--set scenario.seed=3`` still works).
    """
    ctx = Ctx()
    text = _read(path, ctx)
    scen = None if scenario is None else (_read(scenario, ctx), str(scenario))
    return _load(text, str(path), overrides, scen, ctx)


def _problem_ctx(problem: ProblemSpec) -> Ctx:
    """Issue collector knowing what a scenario is checked and generated against."""
    return Ctx(
        agents=problem.agents,
        capacity=problem.obstacles.capacity,
        separation=problem.separation,
        obstacles=problem.obstacles,
    )


def load_scenario_text(
    text: str, filename: str, problem: ProblemSpec, overrides: Sequence[str] = ()
) -> ScenarioSpec:
    """Validate a scenario mapping against ``problem`` (its agents and obstacle capacity)."""
    ctx = _problem_ctx(problem)
    snode = _unwrap_scenario(compose(text, filename, 0, ctx, path="scenario"))
    if snode is None:
        ctx.add((f"{filename}:1", (0, 1)), "scenario", "the scenario file is empty")
    return _scenario_of(snode, f"{filename}:1", overrides, ctx)


def scenario_from_dict(
    data: dict[str, Any],
    problem: ProblemSpec,
    source: str = "<dict>",
    overrides: Sequence[str] = (),
) -> ScenarioSpec:
    """Validate a scenario mapping given as plain data (``source`` names it in issues);
    a ``generator.family`` in it is generated for ``problem``."""
    ctx = _problem_ctx(problem)
    return _scenario_of(from_python(data, source, (0, 0)), source, overrides, ctx)


def _scenario_of(snode: Any, loc: str, overrides: Sequence[str], ctx: Ctx) -> Any:
    """Build a located scenario mapping (``loc`` blames the mapping itself)."""
    if isinstance(snode, Node):
        snode.loc, snode.order = loc, (0, 1)
    root = Node("map", {"scenario": snode}, loc, (0, 1)) if isinstance(snode, Node) else BAD
    root = splice_overrides(root, overrides, ctx, only_prefix="scenario")
    scen = BAD
    if isinstance(root, Node):
        node = root.value.get("scenario")
        scen = build_section("scenario", "scenario", node, (loc, (0, 1)), ctx)
    ctx.raise_if_any()
    return scen


def load_scenario(
    path: str | Path, problem: ProblemSpec, overrides: Sequence[str] = ()
) -> ScenarioSpec:
    """Load a scenario file (just the scenario mapping) for ``--scenario FILE``."""
    ctx = Ctx()
    text = _read(path, ctx)
    ctx.raise_if_any()
    return load_scenario_text(text or "", str(path), problem, overrides)


def spec_from_dict(
    data: dict[str, Any], source: str = "<dict>", overrides: Sequence[str] = ()
) -> ProblemSpec:
    """Validate plain data (e.g. a manifest's ``ProblemSpec.to_dict()``) like a file."""
    ctx = Ctx()
    root = splice_overrides(from_python(data, source, (0, 0)), overrides, ctx)
    spec = build_problem(root, source, ctx)
    ctx.raise_if_any()
    return spec


def validate_spec(spec: ProblemSpec) -> ProblemSpec:
    """Re-validate a programmatically built or ``replace``d spec (raises ProblemFileError)."""
    return spec_from_dict(spec.to_dict(), "<spec>")


def apply_overrides(spec: ProblemSpec, overrides: Sequence[str]) -> ProblemSpec:
    """Apply ``KEY=VALUE`` overrides to a validated spec and re-validate.

    Scenario positions are stored resolved, so ``agents=...`` needs new positions too; to
    sweep the agent count, load the file again with the override instead.
    """
    return spec_from_dict(spec.to_dict(), "<spec>", overrides)
