# yaml-language-server: $schema=problem.schema.json
# A swarm in a changing world: tall cylinders that move across the agents' routes
# (docs/simulation.md, "Scenario families": intruder:SEED).
#
#   cnmpc-gen simulate problems/intruders.yaml                        # intruder:0, 4 agents
#   cnmpc-gen simulate problems/intruders.yaml --scenario intruder:17 --set agents=6
#   cnmpc-gen campaign problems/intruders.yaml --scenarios intruder:0-99 --out runs/intruders
#
# Starts and targets are the random family's (its knobs under scenario.generator.random); one
# or two cylinders of radius 0.3-0.6 m cross the routes at 0.5-1.5 m/s, each starting at least
# 2 m from every agent. The solver is sent every cylinder's velocity and predicts it moving at
# that velocity over the horizon (docs/model.md). Every key not written here has its default
# (docs/problem-file.md); the solver settings are those of random.yaml.

name: intruders
agents: 4                  # any Na: the layout is generated for it (--set agents=N)

separation:
  margin: 0.1              # plan with r_safety + 0.1 m against plant noise (the paper: 0)
  vertical_margin: 0.1     # and with L + 0.1 m: pairs passing one above the other (the paper: 0)
  recovery: null           # fixed margins

obstacles:
  capacity: 2              # cylinder slots: the family's 1-2 moving cylinders
  margin: 0.1              # plan with every radius + 0.1 m (the paper: 0), m

# cnmpc-gen's recommended solver settings, as in random.yaml (docs/solver.md).
solver:
  method: alm
  scaling: normalized
  initial_penalty: 1000.0
  max_penalty: 1.0e6
  max_outer_iterations: 10
  max_inner_iterations: 150
  warm_start_duals: true
  unreachable_ratio: 0.9
  cap_stationarity_tolerance: 100.0

scenario:
  seed: 0                  # plant-noise seed (not the layout)
  noise: {position: 0.01, velocity: 0.005, attitude: 0.001}   # per-step std devs: m, m/s, rad
  generator:
    family: intruder       # the loader generates the scenario (start, references, obstacles,
                           # duration are left out)
    seed: 0                # layout seed
    random:                # the starts and targets: random's area, band, spacing, clearance
      x: [-4.0, 4.0]
      y: [-4.0, 4.0]
      altitude: [0.5, 2.0]
      spacing: 1.0         # least horizontal distance between two starts / two targets, m
      clearance: 0.5       # least distance of a target from a cylinder over the last 2 s, m
    intruder:              # intruder:SEED -- moving cylinders across the routes
      cylinders: [1, 2]    # count [min, max], clipped to obstacles.capacity
      cylinder_radius: [0.3, 0.6]   # m
      cylinder_height: [6.0, 10.0]  # m, centred on the middle of the band
      speed: [0.5, 1.5]    # m/s
      start_distance: 2.0  # least distance of a surface from every start at t = 0, m
      motion: constant     # constant | random_turn (the truth wanders off the prediction)
      turn_rate: 0.5       # random_turn: rad / sqrt(s)
      duration: null       # s; null = 6 s + 1 s per metre of the longest start-target leg
