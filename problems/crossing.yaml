# yaml-language-server: $schema=problem.schema.json
# Crossing: four agents swap to their antipodes through the same point (docs/model.md, reference scenario 2).
# Only what differs from the defaults is written; formation.yaml lists every key and its default.

name: crossing
agents: 4                  # the positions below are explicit, so this file is for 4 agents

# cnmpc-gen's recommended solver settings (docs/solver.md); the paper's are the schema
# defaults (method: penalty, scaling: none, c0 = 10, 4 outer iterations, no margins).
solver:
  method: alm
  scaling: normalized
  initial_penalty: 1000.0
  max_penalty: 1.0e6
  max_outer_iterations: 10      # the paper uses 5 (penalty method) here
  max_inner_iterations: 150
  warm_start_duals: true
  unreachable_ratio: 0.9

separation:
  margin: 0.1              # plan with r_safety + 0.1 m against plant noise
  vertical_margin: 0.1     # and with L + 0.1 m: pairs passing one above the other (the paper: 0)
  recovery: null           # fixed margins; 0.5: adaptive (opt-in, docs/solver.md "Adaptive margins")

obstacles:
  capacity: 1              # one (unused) obstacle slot, so the solver can take one at run time
  margin: 0.1              # added to the radius of any obstacle given at run time, m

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
