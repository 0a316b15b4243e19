"""Experiments over many flights: the benchmark, campaigns, and the audit of a flight's steps.

The benchmark's scenario list is here, not in the bench module, so that the CLI can offer
its choices without importing the bench.
"""

from contextlib import AbstractContextManager, nullcontext

#: Scenarios `cnmpc-gen bench` flies (its --scenario choices): the formation's line, the same
#: route as a 2-D grid, and the line with room beyond the planning radius (the last two are
#: files in problems/scenarios/).
BENCH_SCENARIOS = ("line", "grid", "line_wide")


def no_bar(*_: object) -> AbstractContextManager[None]:
    """The progress bar of a caller that shows none: a context yielding no callback."""
    return nullcontext(None)
