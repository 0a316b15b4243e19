# yaml-language-server: $schema=problem.schema.json
# Obstacle course: six agents fly 16 m along x through four cylinders (docs/model.md, reference scenario 3).
# Only what differs from the defaults is written; formation.yaml lists every key and its default.

name: obstacle_course
agents: 6

# cnmpc-gen's recommended solver settings (docs/solver.md); the paper's are the schema
# defaults (method: penalty, scaling: none, c0 = 10, 4 outer iterations, no margins).
solver:
  method: alm
  scaling: normalized
  initial_penalty: 1000.0
  max_penalty: 1.0e6
  max_outer_iterations: 10
  max_inner_iterations: 150
  warm_start_duals: true
  unreachable_ratio: 0.9

separation:
  margin: 0.1              # plan with r_safety + 0.1 m against plant noise
  vertical_margin: 0.1     # and with L + 0.1 m: pairs passing one above the other (the paper: 0)
  recovery: null           # fixed margins; 0.5: adaptive (opt-in, docs/solver.md "Adaptive margins")

obstacles:
  capacity: 4              # four cylinders in the run-time parameter
  margin: 0.1              # plan with every radius + 0.1 m, m

scenario:
  duration: 20.0           # s
  # Agent i = 0..5 starts hovering at (0, 0.6 (i - 2.5), 1): a line across y, 0.6 m apart.
  start:
    line: {center: [0, 0, 1], axis: [0, 1, 0], spacing: 0.6}
  references:
    - at: 0.0              # the same line, 16 m further along x
      positions:
        line: {center: [16, 0, 1], axis: [0, 1, 0], spacing: 0.6}
  obstacles:               # vertical cylinders, 10 m tall, centred at z = 1
    - {center: [4, 0.5, 1], radius: 0.6, height: 10}
    - {center: [7, -0.9, 1], radius: 0.7, height: 10}
    - {center: [10, 0.4, 1], radius: 0.9, height: 10}
    - {center: [13, -0.5, 1], radius: 0.5, height: 10}
