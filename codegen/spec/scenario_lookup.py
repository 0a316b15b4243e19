"""``--scenario NAME|FILE|FAMILY:SEED``: find a scenario and apply it to a loaded problem.

Apart from :mod:`codegen.spec.scenarios` (the generators, which the loader uses while it
builds a spec) because finding a scenario file needs the loader itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from codegen.errors import Issue, ProblemFileError, ScenarioError
from codegen.spec.loader import load_scenario, scenario_from_dict
from codegen.spec.models import ProblemSpec
from codegen.spec.scenarios import FAMILIES, SHIPPED_SCENARIOS, parse_family

__all__ = ["resolve_scenario", "scenario_names"]


def scenario_names(problem_file: str | Path | None = None) -> list[str]:
    """Names ``--scenario NAME`` finds: ``scenarios/*.yaml`` next to the problem, shipped ones."""
    dirs = [SHIPPED_SCENARIOS]
    if problem_file is not None:
        dirs.insert(0, Path(problem_file).parent / "scenarios")
    return sorted({p.stem for d in dirs if d.is_dir() for p in d.glob("*.yaml")})


def _scenario_file(name: str, problem_file: str | Path | None) -> Path | None:
    p = Path(name)
    if p.is_file():
        return p
    stem = name if name.endswith((".yaml", ".yml")) else f"{name}.yaml"
    dirs = ([Path(problem_file).parent / "scenarios"] if problem_file is not None else []) + [
        SHIPPED_SCENARIOS
    ]
    return next((d / stem for d in dirs if (d / stem).is_file()), None)


def resolve_scenario(
    name_or_file: str,
    spec: ProblemSpec,
    problem_file: str | Path | None = None,
    overrides: Sequence[str] = (),
) -> ProblemSpec:
    """``spec`` with the scenario ``--scenario NAME_OR_FILE`` names, concrete and validated.

    ``name_or_file``: a scenario file; ``FAMILY:SEED`` (``random:17``, ``swap:3``: generated
    for ``spec`` with its ``scenario.generator`` knobs, keeping its noise and noise seed); or a
    NAME looked up as ``scenarios/NAME.yaml`` next to ``problem_file``, then in the shipped
    ``problems/scenarios/``. ``overrides``: the ``--set`` list; its ``scenario.*`` entries are
    applied on top of the new scenario (the others are already in ``spec``). Raises
    ProblemFileError (location ``--scenario NAME``) for an unknown name, family or seed, or a
    layout that cannot be generated.
    """
    where = f"--scenario {name_or_file}"
    scen_overrides = [o for o in overrides if o.strip().startswith("scenario.")]
    path = _scenario_file(name_or_file, problem_file)
    if path is not None:
        return spec.replace(scenario=load_scenario(path, spec, scen_overrides))
    try:
        fam = parse_family(name_or_file)
    except ScenarioError as e:
        raise ProblemFileError([Issue(where, "", e.message)]) from None
    if fam is None:
        known = ", ".join(scenario_names(problem_file)) or "none"
        hint = (
            f"; for the generated family use {name_or_file}:SEED (e.g. {name_or_file}:0)"
            if name_or_file in FAMILIES
            else ""
        )
        raise ProblemFileError(
            [
                Issue(
                    where,
                    "",
                    f"no scenario file or name "
                    f"'{name_or_file}'{hint} (names: {known}; families: "
                    f"{', '.join(f + ':SEED' for f in FAMILIES)})",
                )
            ]
        )
    family, seed = fam
    base = spec.scenario.to_dict() if spec.scenario is not None else {}
    data: dict[str, Any] = {k: base[k] for k in ("seed", "noise", "outer_iterations") if k in base}
    data["generator"] = {**(base.get("generator") or {}), "family": family, "seed": seed}
    return spec.replace(scenario=scenario_from_dict(data, spec, where, scen_overrides))
