"""C generation: the kernels through CasADi's code generator into one C file and its header."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca

from codegen.symbolic.kernels import Kernels

C_BASENAME = "kernels"


@dataclass(frozen=True)
class CSource:
    """Generated C: file name -> text, and the C symbol of every kernel."""

    files: dict[str, str]
    symbols: dict[str, str]

    @property
    def size_bytes(self) -> int:
        return sum(len(t.encode()) for t in self.files.values())


def generate_c(kernels: Kernels, prefix: str) -> CSource:
    """Generate C for the kernels, every symbol starting with `prefix` (so several crates can
    be linked into one program without clashes)."""
    opts: dict[str, Any] = {
        "with_header": True,
        "casadi_real": "double",
        "casadi_int": "long long int",
        "cpp": False,
        "verbose": False,
        "prefix": f"{prefix}_",
    }
    gen = ca.CodeGenerator(f"{C_BASENAME}.c", opts)
    symbols = {}
    for fn in kernels.all():
        symbol = f"{prefix}_{fn.name()}"
        args = fn.sx_in()
        # cse: the adjoint repeats sin/cos of the attitude (10 calls -> 4) and the pair and
        # rate kernels share their [.]_+ terms; fewer instructions, same values.
        gen.add(
            ca.Function(symbol, args, fn.call(args), fn.name_in(), fn.name_out(), {"cse": True})
        )
        symbols[fn.name()] = symbol
    with tempfile.TemporaryDirectory() as tmp:
        gen.generate(str(Path(tmp)) + "/")
        files = {p.name: p.read_text() for p in sorted(Path(tmp).iterdir())}
    return CSource(files, symbols)
