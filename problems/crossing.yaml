# Crossing: four agents swap to their antipodes through the same point (problem.md scenario 2).
# Only what differs from the defaults is written; formation.yaml lists every key and its default.

name: crossing
agents: 4                  # the positions below are explicit, so this file is for 4 agents

solver:
  max_outer_iterations: 5  # the paper uses 5 outer iterations for this scenario

obstacles:
  capacity: 1              # one (unused) obstacle slot, so the solver can take one at run time

scenario:
  duration: 10.0           # s
  start:                   # agents start hovering 1 m up on a circle of radius 2 m
    - [2, 0, 1]
    - [-2, 0, 1]
    - [0, 2, 1]
    - [0, -2, 1]
  references:
    - at: 0.0              # each agent's reference is its antipode
      positions:
        - [-2, 0, 1]
        - [2, 0, 1]
        - [0, -2, 1]
        - [0, 2, 1]
  obstacles: []            # no obstacles in this run
