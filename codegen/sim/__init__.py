"""Closed-loop use of a built solver: the log, the loop, summaries, figures, the benchmark."""

#: Scenarios `cnmpc-gen bench` flies (its --scenario choices): the formation's line, the same
#: route as a 2-D grid, and the line with room beyond the planning radius (the last two are
#: files in problems/scenarios/). Here, not in the bench module, so the CLI need not import it.
BENCH_SCENARIOS = ("line", "grid", "line_wide")
