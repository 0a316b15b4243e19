"""The flight matrix of a campaign: option parsing, validation and expansion (writes nothing).

A campaign flies every combination of variant (the ``--grid`` values) x scenario x agent count
x noise seed x controller. :func:`plan_campaign` loads and validates every variant and agent
count, checks every scenario name, resolves every flight's scenario and computes the crate
each one needs, so that bad input fails here, before a build or a file. A generated layout
that cannot be placed (``swap:3`` for 9 agents in a small circle) is not bad input: that flight
becomes a failed row (``Flight.error``) and the campaign goes on.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import shlex
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import yaml

from codegen.errors import Issue, ProblemFileError, ScenarioError
from codegen.sim.controllers import CONTROLLERS
from codegen.sim.loop import effective_spec
from codegen.spec.loader import load_problem
from codegen.spec.models import ProblemSpec
from codegen.spec.scenario_lookup import resolve_scenario
from codegen.spec.scenarios import SHIPPED_SCENARIOS, parse_family

#: ``--scenarios`` token naming the problem file's own scenario section.
OWN_SCENARIO = "problem"
PLANTS = ("model",)
NO_TIME_LIMIT = "solver.max_time_ms=null"


# --------------------------------------------------------------------------- parsing


def _parts(text: str | None) -> list[str]:
    """The non-empty items of a comma list, stripped."""
    return [part.strip() for part in (text or "").split(",") if part.strip()]


def parse_int_list(text: str | None, what: str) -> list[int]:
    """``"2-9"``, ``"2,4,6"`` or ``"1-3,7"`` -> sorted distinct ints; ValueError naming
    ``what`` (e.g. ``--agents``) on anything else. ``""`` -> [] (an empty matrix)."""
    out: set[int] = set()
    for part in _parts(text):
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)|(\d+)", part)
        if m is None:
            raise ValueError(
                f"{what} {text}: '{part}' is neither an integer >= 0 nor a "
                "range A-B (e.g. 2-9 or 2,4,6)"
            )
        if m[3] is not None:
            out.add(int(m[3]))
            continue
        lo, hi = int(m[1]), int(m[2])
        if lo > hi:
            raise ValueError(f"{what} {text}: the range '{part}' is empty ({lo} > {hi})")
        out.update(range(lo, hi + 1))
    return sorted(out)


def parse_scenarios(text: str | None) -> list[str]:
    """``--scenarios`` comma list -> tokens, with ``FAMILY:A-B`` expanded to ``FAMILY:A`` ..
    ``FAMILY:B``. ``problem`` is the problem's own scenario. Order kept, duplicates dropped."""
    out: list[str] = []
    for part in _parts(text):
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_-]*):(\d+)\s*-\s*(\d+)", part)
        if m is None:
            names = [part]
        else:
            lo, hi = int(m[2]), int(m[3])
            if lo > hi:
                raise ValueError(
                    f"--scenarios {text}: the seed range '{part}' is empty ({lo} > {hi})"
                )
            names = [f"{m[1]}:{s}" for s in range(lo, hi + 1)]
        out += [n for n in names if n not in out]
    return out


@dataclass(frozen=True)
class GridAxis:
    """One ``--grid KEY=LIST``: a problem-file key and the values it takes."""

    key: str
    values: tuple[Any, ...]
    text: str  # as given, for messages


def parse_grid(items: Sequence[str]) -> list[GridAxis]:
    """``KEY=[v1, v2, ...]`` (a YAML flow list; list values such as weights allowed) -> axes.
    ValueError for a missing ``=``, a value that is not a non-empty list, a repeated key or
    ``agents`` (use ``--agents``)."""
    axes: list[GridAxis] = []
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(
                f"--grid {item}: expected KEY=LIST, e.g. --grid 'separation.margin=[0, 0.05, 0.1]'"
            )
        if key == "agents":
            raise ValueError(f"--grid {item}: use --agents for the agent counts")
        try:
            values = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ValueError(f"--grid {item}: the values are not a YAML flow list ({e})") from None
        if not isinstance(values, list) or not values:
            raise ValueError(
                f"--grid {item}: the values must be a non-empty YAML list, e.g. {key}=[a, b]"
            )
        if any(a.key == key for a in axes):
            raise ValueError(f"--grid {item}: the key {key} is already a grid axis")
        axes.append(GridAxis(key, tuple(values), item))
    return axes


# --------------------------------------------------------------------------- the matrix


def _value_text(v: Any) -> str:
    """A grid value as the text of a ``--set KEY=VALUE`` (JSON is YAML flow syntax)."""
    return json.dumps(v, separators=(",", ":"))


@dataclass(frozen=True)
class Variant:
    """One point of the grid: its values in axis order (empty: the problem as given)."""

    values: tuple[tuple[str, Any], ...] = ()

    @property
    def overrides(self) -> tuple[str, ...]:
        return tuple(f"{k}={_value_text(v)}" for k, v in self.values)

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={_value_text(v)}" for k, v in self.values) or "base"

    def as_json(self) -> str:
        return json.dumps(dict(self.values), sort_keys=True)


@dataclass(frozen=True)
class FlightKey:
    """What makes a flight the same flight (resume skips a key already in the table)."""

    variant_hash: str
    scenario: str
    agents: int
    seed: int
    controller: str
    plant: str

    def as_tuple(self) -> tuple:
        return (
            self.variant_hash,
            self.scenario,
            self.agents,
            self.seed,
            self.controller,
            self.plant,
        )


@dataclass
class Flight:
    """One flight to fly: its key, the exact spec (effective: ready to build and fly), the crate
    it needs (content hash; None for a controller without one) and how to replay it.
    ``error`` is set (and ``spec`` None) when its scenario cannot be generated."""

    key: FlightKey
    variant: Variant
    spec: ProblemSpec | None
    crate_hash: str | None
    steps: int | None
    replay: str
    flight_id: str
    r_safety: float
    error: str = ""
    #: also log every step's predicted positions (kept logs: for the replay and the audit)
    log_predictions: bool = False


@dataclass
class Campaign:
    """A validated, expanded campaign (nothing built, nothing written yet)."""

    problem_file: str
    problem: str
    overrides: tuple[str, ...]
    flights: list[Flight]
    notes: list[str] = field(default_factory=list)
    crate_specs: dict[str, ProblemSpec] = field(default_factory=dict)  #: hash -> spec to build


def _hash(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def variant_hash(spec: ProblemSpec, steps: int | None) -> str:
    """Hash of everything a variant changes: the whole spec but the agent count and the
    scenario (their own key columns), plus the step count."""
    d = {k: v for k, v in spec.to_dict().items() if k not in ("agents", "scenario")}
    return _hash({"spec": d, "steps": steps})[:16]


def _grid_error(
    e: ProblemFileError, variant: Variant, axes: Sequence[GridAxis]
) -> ProblemFileError:
    """The loader's ``--set KEY=VALUE`` issues of grid keys, located at the ``--grid``."""
    by_set = {f"--set {o}": (a, o) for a, o in zip(axes, variant.overrides, strict=True)}
    issues = []
    for i in e.issues:
        if i.location in by_set:
            axis, o = by_set[i.location]
            issues.append(
                Issue(f"--grid {axis.text} (value {o.partition('=')[2]})", i.path, i.message)
            )
        else:
            issues.append(i)
    return ProblemFileError(issues)


def _safe(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in text)


def _scenario_path(token: str, problem_file: str | Path) -> Path | None:
    """The file ``--scenario TOKEN`` names (as :func:`resolve_scenario` finds it), or None."""
    p = Path(token)
    if p.is_file():
        return p
    stem = token if token.endswith((".yaml", ".yml")) else f"{token}.yaml"
    for d in (Path(problem_file).parent / "scenarios", SHIPPED_SCENARIOS):
        if (d / stem).is_file():
            return d / stem
    return None


def _fixed_agents(data: Any) -> int | None:
    """The agent count a scenario mapping fixes (an explicit ``start`` list), else None."""
    if not isinstance(data, dict):
        return None
    if isinstance(data.get("scenario"), dict):
        data = data["scenario"]
    gen = data.get("generator")
    if isinstance(gen, dict) and gen.get("family"):
        return None
    start = data.get("start")
    return len(start) if isinstance(start, list) else None


def _read_yaml(path: str | Path) -> Any:
    try:
        return yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return None  # the loader reports a broken file with its location


def replay_command(
    problem_file: str,
    scenario: str,
    agents: int,
    seed: int,
    overrides: Sequence[str],
    steps: int | None,
    controller: str,
) -> str:
    """The ``cnmpc-gen simulate`` command that flies exactly this flight again."""
    args = ["cnmpc-gen", "simulate", problem_file]
    if scenario != OWN_SCENARIO:
        args += ["--scenario", scenario]
    for o in (*overrides, f"agents={agents}"):
        args += ["--set", o]
    args += ["--seed", str(seed)]
    if steps is not None:
        args += ["--steps", str(steps)]
    if controller == "ipopt":
        args += ["--controller", "ipopt"]
    else:
        args += ["--transport", "inproc"]
    return shlex.join(args)


def baseline_flights(n: int, share: float) -> list[int]:
    """Indices (of n flights) that also fly the baseline: evenly spread, round(n * share)."""
    return [i for i in range(n) if math.floor((i + 1) * share) > math.floor(i * share)]


def ipopt_available() -> str | None:
    """None when the IPOPT baseline controller can be used here, else why not."""
    try:
        import codegen.verify.ipopt_controller  # noqa: F401
    except ImportError as e:
        return f"the IPOPT baseline is not available ({e})"
    return None


def _check_options(controller: str, plant: str, baseline_share: float, steps: int | None) -> None:
    """ValueError naming the option for a controller, plant, share or step count not taken."""
    if controller not in CONTROLLERS:
        raise ValueError(f"--controller {controller}: one of {', '.join(CONTROLLERS)}")
    if plant not in PLANTS:
        raise ValueError(f"--plant {plant}: one of {', '.join(PLANTS)}")
    if not (0.0 <= baseline_share <= 1.0):
        raise ValueError(f"--baseline-share {baseline_share}: a share between 0 and 1")
    if baseline_share and controller != "crate":
        raise ValueError(
            "--baseline-share needs --controller crate (it adds IPOPT flights "
            "to the built solver's)"
        )
    if (controller == "ipopt" or baseline_share) and (why := ipopt_available()):
        raise ValueError(f"--controller ipopt: {why}")
    if steps is not None and steps < 0:
        raise ValueError(f"--steps {steps}: must be >= 0")


@dataclass
class _Planner:
    """One campaign's expansion: what all its flights share, and the crates found so far."""

    problem_file: str
    user: tuple[str, ...]  #: the user's overrides (and the lifted time limit)
    axes: list[GridAxis]
    seeds: list[int] | None  #: None: each scenario's own noise seed
    controller: str
    plant: str
    steps: int | None
    log_predictions: bool
    crate_specs: dict[str, ProblemSpec] = field(default_factory=dict)  #: hash -> spec to build
    #: (variant hash, agents, max outer iterations) -> crate content hash
    crate_hashes: dict[tuple, str] = field(default_factory=dict)

    def scenario_agents(
        self, tokens: list[str], base: ProblemSpec, agent_counts: list[int], notes: list[str]
    ) -> list[tuple[str, list[int]]]:
        """The agent counts each scenario flies: a scenario with explicit starts fixes its
        own (noted in ``notes`` when that overrides ``--agents``). Bad names raise."""
        per_token: list[tuple[str, list[int]]] = []
        for tok in tokens:
            fixed = None
            if tok == OWN_SCENARIO:
                if base.scenario is None:
                    raise ValueError(
                        f"{self.problem_file}: no scenario section, so --scenarios "
                        f"{OWN_SCENARIO} has nothing to fly (name a scenario)"
                    )
                fixed = _fixed_agents((_read_yaml(self.problem_file) or {}).get("scenario"))
            else:
                try:
                    fam = parse_family(tok)
                except ScenarioError as e:
                    raise ProblemFileError([Issue(f"--scenarios {tok}", "", e.message)]) from None
                if fam is None:
                    path = _scenario_path(tok, self.problem_file)
                    if path is None:
                        # raises its clear error
                        resolve_scenario(tok, base, self.problem_file, self.user)
                        raise ValueError(f"--scenarios {tok}: no such scenario")
                    fixed = _fixed_agents(_read_yaml(path))
            if fixed is not None and agent_counts != [fixed]:
                notes.append(
                    f"scenario {tok} has a fixed agent count ({fixed}): --agents is "
                    f"ignored for it, it flies with {fixed} agents"
                )
            per_token.append((tok, [fixed] if fixed is not None else agent_counts))
        return per_token

    def crate_hash(self, vhash: str, agents: int, eff: ProblemSpec) -> str:
        """The content hash of the crate a flight of ``eff`` needs (computed once per
        variant, agent count and outer-iteration cap; its spec kept for the build)."""
        from codegen.backend.build import problem_hash

        ck = (vhash, agents, eff.solver.max_outer_iterations)
        if ck not in self.crate_hashes:
            self.crate_hashes[ck] = problem_hash(eff)
            self.crate_specs.setdefault(self.crate_hashes[ck], eff)
        return self.crate_hashes[ck]

    def variant_flights(
        self, variant: Variant, per_token: list[tuple[str, list[int]]]
    ) -> list[Flight]:
        """Every flight of one grid point: scenarios x their agent counts x seeds."""
        vo = self.user + variant.overrides
        specs: dict[int, ProblemSpec] = {}
        for na in sorted({n for _, ns in per_token for n in ns}):
            try:
                specs[na] = load_problem(self.problem_file, (*vo, f"agents={na}"))
            except ProblemFileError as e:
                raise _grid_error(e, variant, self.axes) from None
        vhash = variant_hash(next(iter(specs.values())), self.steps)
        replay_overrides = tuple(o for o in vo if not o.startswith("agents="))
        flights: list[Flight] = []
        for tok, counts in per_token:
            for na in counts:
                sp = specs[na]
                error, fspec = "", None
                try:
                    fspec = (
                        sp
                        if tok == OWN_SCENARIO
                        else resolve_scenario(tok, sp, self.problem_file, vo)
                    )
                except ProblemFileError as e:
                    if parse_family(tok) is None:
                        raise  # a scenario file that does not fit: bad input
                    error = f"scenario {tok} for {na} agents: {e}"
                fseeds = (
                    self.seeds
                    if self.seeds is not None
                    else [(fspec or sp).scenario.seed if (fspec or sp).scenario else 0]
                )
                for seed in fseeds:
                    key = FlightKey(vhash, tok, na, int(seed), self.controller, self.plant)
                    eff = None if fspec is None else effective_spec(fspec)
                    chash = None
                    if eff is not None and self.controller == "crate":
                        chash = self.crate_hash(vhash, na, eff)
                    replay = replay_command(
                        self.problem_file,
                        tok,
                        na,
                        int(seed),
                        replay_overrides,
                        self.steps,
                        self.controller,
                    )
                    flights.append(
                        Flight(
                            key,
                            variant,
                            eff,
                            chash,
                            self.steps,
                            replay,
                            flight_id(key),
                            sp.separation.r_safety,
                            error,
                            self.log_predictions,
                        )
                    )
        return flights

    def baseline(self, flights: list[Flight], share: float) -> list[Flight]:
        """The IPOPT twins of an evenly spread ``share`` of ``flights``."""
        out = []
        for i in baseline_flights(len(flights), share):
            f = flights[i]
            k = dataclasses.replace(f.key, controller="ipopt")
            out.append(
                Flight(
                    k,
                    f.variant,
                    f.spec,
                    None,
                    f.steps,
                    replay_command(
                        self.problem_file,
                        k.scenario,
                        k.agents,
                        k.seed,
                        tuple(
                            o
                            for o in self.user + f.variant.overrides
                            if not o.startswith("agents=")
                        ),
                        f.steps,
                        "ipopt",
                    ),
                    flight_id(k),
                    f.r_safety,
                    f.error,
                    f.log_predictions,
                )
            )
        return out


def plan_campaign(
    problem_file: str,
    overrides: Sequence[str] = (),
    scenarios: str | None = OWN_SCENARIO,
    agents: str | None = None,
    seeds: str | None = None,
    grid: Sequence[str] = (),
    controller: str = "crate",
    baseline_share: float = 0.0,
    steps: int | None = None,
    keep_time_limit: bool = False,
    plant: str = "model",
    log_predictions: bool = False,
) -> Campaign:
    """Validate and expand a campaign; raises ProblemFileError / ValueError (nothing written).

    ``agents``/``seeds``: ranges or lists (default: the problem's agent count, the scenario's
    noise seed); ``grid``: ``KEY=LIST`` items; ``controller``: ``crate`` (the built solver)
    or ``ipopt`` (the exact baseline); ``baseline_share``: with ``crate``, the share of the
    flights also flown by ``ipopt``. The wall-clock limit is removed
    (``solver.max_time_ms=null``) unless ``keep_time_limit``. ``log_predictions``: every
    flight also logs its plans (``simulate(log_predictions=True)``; no effect on the flight).
    """
    _check_options(controller, plant, baseline_share, steps)
    axes = parse_grid(grid)
    tokens = parse_scenarios(scenarios)
    user = tuple(overrides) + (() if keep_time_limit else (NO_TIME_LIMIT,))
    try:
        base = load_problem(problem_file, user)
    except OSError as e:
        raise FileNotFoundError(
            f"{problem_file}: cannot read the problem file: {e.strerror or e}"
        ) from e
    agent_counts = parse_int_list(agents, "--agents") if agents is not None else [base.agents]
    seed_list = parse_int_list(seeds, "--seeds") if seeds is not None else None
    variants = [
        Variant(tuple(zip([a.key for a in axes], vals, strict=True)))
        for vals in product(*(a.values for a in axes))
    ]
    planner = _Planner(
        problem_file, user, axes, seed_list, controller, plant, steps, log_predictions
    )
    notes: list[str] = []
    per_token = planner.scenario_agents(tokens, base, agent_counts, notes)
    flights = [f for variant in variants for f in planner.variant_flights(variant, per_token)]
    if baseline_share:
        flights += planner.baseline(flights, baseline_share)
    if not flights:
        raise ValueError(
            "the campaign matrix is empty: no flights to fly (check --scenarios, "
            "--agents, --seeds and --grid)"
        )
    return Campaign(str(problem_file), base.name, user, flights, notes, planner.crate_specs)


def flight_id(key: FlightKey) -> str:
    """A file-name-safe id of a flight (its log folder's name)."""
    return (
        f"{_safe(key.scenario)}-na{key.agents}-s{key.seed}-{key.controller}-"
        f"{key.plant}-{key.variant_hash[:8]}"
    )


__all__ = [
    "NO_TIME_LIMIT",
    "OWN_SCENARIO",
    "PLANTS",
    "Campaign",
    "Flight",
    "FlightKey",
    "GridAxis",
    "Variant",
    "baseline_flights",
    "flight_id",
    "ipopt_available",
    "parse_grid",
    "parse_int_list",
    "parse_scenarios",
    "plan_campaign",
    "replay_command",
    "variant_hash",
]
