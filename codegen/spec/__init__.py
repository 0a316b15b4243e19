"""Stage 1: the problem statement (spec dataclasses, problem-file loader, layouts)."""

from pathlib import Path

#: The problem files shipped with the source tree (problems/), next to the package.
SHIPPED_PROBLEMS = Path(__file__).resolve().parents[2] / "problems"
