# yaml-language-server: $schema=problem.schema.json
# A swarm in a changing world: every agent tracks its own moving reference, a circle or a
# figure-eight, and the paths cross (docs/simulation.md, "Scenario families": track:SEED).
#
#   cnmpc-gen simulate problems/tracks.yaml                           # track:0, 4 agents
#   cnmpc-gen simulate problems/tracks.yaml --scenario track:17 --set agents=6
#   cnmpc-gen campaign problems/tracks.yaml --scenarios track:0-99 --out runs/tracks
#
# A trajectory build: every step the loop sends each agent's reference window [t, t + N ts]
# (p's reference_trajectory block) and stage j's cost tracks row j (docs/model.md). Agents
# start at rest at their trajectory's t = 0 point. Every key not written here has its default
# (docs/problem-file.md); the solver settings are those of random.yaml.

name: tracks
agents: 4                  # any Na: the layout is generated for it (--set agents=N)

reference:
  kind: trajectory         # track a window of reference states (setpoint: one x_ref)

separation:
  margin: 0.1              # plan with r_safety + 0.1 m against plant noise (the paper: 0)
  vertical_margin: 0.1     # and with L + 0.1 m: pairs passing one above the other (the paper: 0)
  recovery: null           # fixed margins

obstacles:
  capacity: 1              # one slot (the track family places no cylinders)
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
    family: track          # the loader generates the scenario (start, references,
                           # trajectories, duration are left out)
    seed: 0                # layout seed
    track:                 # track:SEED -- circles and figure-eights whose paths cross
      x: [-1.5, 1.5]       # area of the paths' centres, m
      y: [-1.5, 1.5]
      altitude: [0.8, 1.6] # band of the paths' altitudes (within the separation half-height)
      radius: [1.0, 2.0]   # m
      speed: [0.5, 1.5]    # m/s along the path
      figure_eight: 0.5    # share of figure-eights; the others are circles
      spacing: 1.0         # least horizontal distance between two starts, m
      duration: null       # s; null = 2 s + the longest lap, at most 22 s
