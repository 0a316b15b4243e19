# yaml-language-server: $schema=../scenario.schema.json
# The formation's flight with room between the agents (docs/performance.md, "Room beyond the
# planning radius"): the same line, take-off and route past the cylinder as the formation, but
# 0.7 m apart instead of 0.5 m. The shipped planning radius is r_safety + margin = 0.5 m, so
# every neighbour pair has 0.2 m to spare for the plant noise instead of none. It separates
# what the solver costs from what an infeasible formation costs.   --scenario line_wide
# (any agents)
duration: 15.0             # s
start:
  line: {center: [0, 0, 0], axis: [0, 1, 0], spacing: 0.7}
references:
  - at: 0.0                # take off to 1 m
    positions:
      line: {center: [0, 0, 1], axis: [0, 1, 0], spacing: 0.7}
  - at: 2.5                # fly 6 m along x, past the cylinder
    positions:
      line: {center: [6, 0, 1], axis: [0, 1, 0], spacing: 0.7}
obstacles:
  - {center: [3, 0, 1], radius: 0.8, height: 10}
