"""Rendering: the Rust crate (and the Python client) from templates/, from a view model.

Files ending in `.j2` are Jinja templates (rendered, suffix dropped); every other file is copied
byte for byte. All values are computed here in Python; the templates only substitute them.
Rendering is deterministic: the same spec gives the same bytes.
"""

from __future__ import annotations

import hashlib
from importlib import resources
from pathlib import Path

import jinja2

from codegen import __version__
from codegen.backend.c_code import CSource
from codegen.backend.toolchain import RUST_MIN_VERSION
from codegen.spec.layout import (
    INPUT_NAMES,
    ND,
    NO,
    NU,
    NX,
    OBSTACLE_FIELDS,
    STATE_NAMES,
    Layout,
)
from codegen.spec.models import AUTO_THREADS_MIN_AGENTS, ProblemSpec
from codegen.symbolic.kernels import KERNEL_NAMES
from codegen.symbolic.margins import coast_steps, recovery_curve

KERNEL_DOCS = {
    "targets": "the offset-free state and input targets of one agent (from x_ref and d).",
    "stage_fwd": "one Euler step, its stage cost and the attitude's sin / cos.",
    "stage_adj": "adjoint of one stage (co-state, input gradients), given the sin / cos.",
    "term": "terminal cost and its gradient.",
    "obs": "one cylinder term, its penalty share and gradient.",
    "coast": "one agent's first positions flown from x0 with u_prev held (adaptive margins).",
    "pair_scale": "the margin scale (s0, cap) of one agent pair (adaptive margins).",
    "pair": "one agent-pair separation term, its penalty share and gradients.",
    "rate": "the four input-rate terms of one agent and step, penalty share and gradients.",
    "observer": "one disturbance-observer update of one agent (estimate, variance, innovation).",
}


def templates_root() -> Path:
    """The installed templates folder (package data `cnmpc_gen_templates`)."""
    return Path(str(resources.files("cnmpc_gen_templates")))


def template_files(sub: str) -> list[Path]:
    """Every file below templates/<sub>, sorted (caches and bytecode left out)."""
    root = templates_root() / sub
    return sorted(
        p
        for p in root.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    )


#: The name of the client package in a crate (python/cnmpc_client/).
CLIENT_PACKAGE = "cnmpc_client"


def client_files() -> list[Path]:
    """The modules of the client package (codegen/runtime/client), which every crate carries
    as python/cnmpc_client/; located by path, not imported (the client is a later stage)."""
    root = Path(__file__).resolve().parent.parent / "runtime" / "client"
    return sorted(root.glob("*.py"))


def templates_digest() -> str:
    """Hash of the crate's template bytes and of the client copied into crates: a new crate
    template or client invalidates caches (other template folders, such as the replay page,
    do not go into a crate)."""
    h = hashlib.sha256()
    root = templates_root()
    for p in template_files("crate"):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    for p in client_files():
        h.update(f"{CLIENT_PACKAGE}/{p.name}".encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def rust_float(v: float) -> str:
    """A Rust f64 literal."""
    text = repr(float(v))
    return text if any(ch in text for ch in ".eE") else text + ".0"


def rust_array_const(head: str, items: list[str]) -> str:
    """`head` (e.g. "pub const X: [f64; 3] = ") and the array literal of `items`, laid out as
    rustfmt lays it out (width 100): one line if it fits, else one item per line when any item
    is longer than 10 characters, else as many items per line as fit."""
    one = f"{head}[{', '.join(items)}];"
    if len(one) <= 100:
        return one
    if max(len(i) for i in items) > 10:
        lines = [f"    {i}," for i in items]
    else:
        lines, line = [], ""
        for i in items:
            nxt = f"{line} {i}," if line else f"    {i},"
            if len(nxt) > 100:
                lines.append(line)
                nxt = f"    {i},"
            line = nxt
        lines.append(line)
    return head + "[\n" + "\n".join(lines) + "\n];"


def rust_option_float(v: float | None) -> str:
    return "None" if v is None else f"Some({rust_float(v)})"


def rust_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def crate_name(spec: ProblemSpec) -> str:
    """Cargo package name of the crate for `spec`."""
    return f"cnmpc_{spec.name.lower()}_{spec.agents}"


def symbol_prefix(spec: ProblemSpec, problem_hash: str) -> str:
    """C symbol prefix, unique per problem so crates can be linked together."""
    return f"cnmpc_{spec.name.lower()}_{problem_hash[:10]}"


def view_model(spec: ProblemSpec, csrc: CSource, problem_hash: str) -> dict:
    """Every value the crate templates substitute."""
    lay = Layout.from_spec(spec)
    s, srv = spec.solver, spec.server
    u_ref = spec.inputs.resolved_reference(spec.model.g)
    return {
        "name": spec.name,
        "crate_name": crate_name(spec),
        "problem_hash": problem_hash,
        "generator_version": __version__,
        "rust_version": RUST_MIN_VERSION,
        "agents": spec.agents,
        "horizon": spec.horizon.N,
        "capacity": spec.obstacles.capacity,
        "ts": rust_float(spec.horizon.ts),
        "g": rust_float(spec.model.g),
        "nx": NX,
        "nu": NU,
        "no": NO,
        "nd": ND,
        "state_names": list(STATE_NAMES),
        "input_names": list(INPUT_NAMES),
        "obstacle_fields": list(OBSTACLE_FIELDS),
        "n_pairs": lay.n_pairs,
        "n_z": lay.n_z,
        "n_p": lay.n_p,
        "n_f": lay.n_f,
        "p_offsets": {b.name: b.offset for b in lay.p_blocks},
        "trajectory": lay.trajectory,
        "f_offsets": {b.name: b.offset for b in lay.f_blocks},
        "u_min": [rust_float(v) for v in spec.inputs.min],
        "u_max": [rust_float(v) for v in spec.inputs.max],
        "u_ref": [rust_float(v) for v in u_ref],
        "rate_max": [rust_float(v) for v in spec.inputs.rate_max],
        "r_pair": rust_float(spec.separation.planning_radius),
        "half_height": rust_float(spec.separation.planning_half_height),
        "depth_set": {
            "r_safety": rust_float(spec.separation.r_safety),
            "margin": rust_float(spec.separation.hard_scale * spec.separation.margin),
            "half_height": rust_float(spec.separation.half_height),
            "vertical_margin": rust_float(
                spec.separation.hard_scale * spec.separation.vertical_margin
            ),
        },
        "recovery_const": rust_array_const(
            "pub const RECOVERY: [f64; N + 1] = ", [rust_float(v) for v in recovery_curve(spec)]
        ),
        "adaptive_margins": "false" if spec.separation.recovery is None else "true",
        "soft_weight": rust_float(spec.separation.soft_price),
        "soft_smoothing": rust_float(spec.separation.soft_smoothing),
        "coast_len": 3 * (coast_steps(spec) + 1),
        "obs_margin": rust_float(spec.obstacles.margin),
        "estimator": {"initial_variance": rust_float(spec.estimator.initial_std**2)},
        "solver": {
            "tolerance": rust_float(s.tolerance),
            "initial_tolerance": rust_option_float(s.initial_tolerance),
            "stationarity_tolerance": rust_option_float(s.stationarity_tolerance),
            "cap_stationarity_tolerance": rust_option_float(s.cap_stationarity_tolerance),
            "max_inner_iterations": s.max_inner_iterations,
            "max_outer_iterations": s.max_outer_iterations,
            "max_gradient_evaluations": (
                "None"
                if s.max_gradient_evaluations is None
                else f"Some({s.max_gradient_evaluations})"
            ),
            "initial_penalty": rust_float(s.initial_penalty),
            "max_penalty": rust_option_float(s.max_penalty),
            "penalty_update_factor": rust_float(s.penalty_update_factor),
            "infeasibility_tolerance": rust_float(s.infeasibility_tolerance),
            "lbfgs_memory": s.lbfgs_memory,
            "max_time_ms": rust_option_float(s.max_time_ms),
            "threads": "None" if s.threads is None else f"Some({s.threads})",
            "auto_threads_min_agents": AUTO_THREADS_MIN_AGENTS,
            "alm": "true" if s.method == "alm" else "false",
            "warm_start_duals": "true" if s.warm_start_duals else "false",
            "unreachable_ratio": rust_option_float(s.unreachable_ratio),
        },
        "server": {
            "ip": srv.ip,
            "port": srv.port,
            "max_request_bytes": lay.max_request_bytes(srv.max_request_bytes),
            "read_timeout_ms": srv.read_timeout_ms,
            "token": "None" if srv.token is None else f"Some({rust_str(srv.token)})",
        },
        "kernel_consts": ", ".join(k.upper() for k in KERNEL_NAMES),
        "kernels": [
            {"name": k, "symbol": csrc.symbols[k], "const": k.upper(), "doc": KERNEL_DOCS[k]}
            for k in KERNEL_NAMES
        ],
    }


def render_tree(sub: str, dest: Path, view: dict) -> list[Path]:
    """Render templates/<sub> into `dest`; returns the written paths (relative)."""
    root = templates_root() / sub
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(root)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,
    )
    written = []
    for src in template_files(sub):
        rel = src.relative_to(root)
        if src.suffix == ".j2":
            rel = rel.with_suffix("")
            text = env.get_template(str(src.relative_to(root))).render(**view)
            data = text.encode()
        else:
            data = src.read_bytes()
        out = dest / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(data)
        written.append(rel)
    return written


def render_crate(spec: ProblemSpec, csrc: CSource, problem_hash: str, dest: Path) -> list[Path]:
    """Write the whole crate (templates + generated C) into `dest`."""
    view = view_model(spec, csrc, problem_hash)
    written = render_tree("crate", dest, view)
    # The C header is named after the problem: include/<name>.h.
    header = Path("include") / f"{spec.name}.h"
    (dest / "include" / "problem.h").rename(dest / header)
    written = [header if w == Path("include") / "problem.h" else w for w in written]
    # The Python client, vendorable from the crate: a copy of the codegen.runtime.client package.
    for src in client_files():
        rel = Path("python") / CLIENT_PACKAGE / src.name
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        (dest / rel).write_bytes(src.read_bytes())
        written.append(rel)
    cdir = dest / "c"
    cdir.mkdir(parents=True, exist_ok=True)
    for fname, text in csrc.files.items():
        (cdir / fname).write_text(text)
        written.append(Path("c") / fname)
    return written
