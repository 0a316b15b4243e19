# yaml-language-server: $schema=problem.schema.json
# Generated scenarios: the two scenario families of cnmpc-gen (docs/simulation.md, "Scenario
# families"), for stress tests beyond the paper's three experiments.
#
#   cnmpc-gen simulate problems/random.yaml                       # random:0, 4 agents
#   cnmpc-gen simulate problems/random.yaml --scenario random:17 --set agents=6
#   cnmpc-gen simulate problems/random.yaml --scenario swap:3 --set agents=8
#   cnmpc-gen simulate problems/random.yaml --set scenario.generator.seed=5 --seed 2
#
# The layout seed (scenario.generator.seed, or SEED in --scenario FAMILY:SEED) only picks the
# layout; the plant noise has its own seed (scenario.seed, or --seed). The same seed gives the
# same scenario, byte for byte; the loader generates it, so start, references, obstacles and
# duration are left out below. Every key not written here has its default (docs/problem-file.md).

name: random
agents: 4                  # any Na: the layout is generated for it (--set agents=N)

separation:
  margin: 0.1              # plan with r_safety + 0.1 m against plant noise (the paper: 0)
  vertical_margin: 0.1     # and with L + 0.1 m: pairs passing one above the other (the paper: 0)
  recovery: null           # fixed margins; 0.5: adaptive (opt-in, docs/solver.md "Adaptive margins")

obstacles:
  capacity: 4              # cylinder slots; a family's cylinder count is clipped to this
  margin: 0.1              # plan with every radius + 0.1 m (the paper: 0), m

# cnmpc-gen's recommended solver settings, as in formation.yaml (docs/solver.md), plus the
# stationarity test at the penalty cap; the paper's are the schema defaults.
solver:
  method: alm
  scaling: normalized
  initial_penalty: 1000.0
  max_penalty: 1.0e6
  max_outer_iterations: 10
  max_inner_iterations: 150
  warm_start_duals: true
  unreachable_ratio: 0.9
  # At c = max_penalty PANOC also needs ||r||_inf / gamma <= 100: 20-25 % fewer unconverged
  # steps at the same work on these families; not in formation.yaml, where it doubles the
  # work (docs/solver.md, "A stationarity test at the penalty cap").
  cap_stationarity_tolerance: 100.0

scenario:
  seed: 0                  # plant-noise seed (not the layout)
  noise: {position: 0.01, velocity: 0.005, attitude: 0.001}   # per-step std devs: m, m/s, rad
  generator:
    family: random         # random | swap; null = no generated scenario (knobs kept for
                           # --scenario FAMILY:SEED)
    seed: 0                # layout seed
    random:                # random:SEED -- starts and targets drawn in an area
      x: [-4.0, 4.0]       # area [min, max] of starts, targets and cylinder centres, m
      y: [-4.0, 4.0]
      altitude: [0.5, 2.0] # band of start and target altitudes, m
      cylinders: [1, 3]    # count [min, max], clipped to obstacles.capacity
      cylinder_radius: [0.3, 0.8]   # m
      cylinder_height: [4.0, 10.0]  # m, centred on the middle of the band
      spacing: 1.0         # least horizontal distance between two starts / two targets (and
                           # between cylinder surfaces); >= r_safety + separation.margin, m
      clearance: 0.5       # least horizontal distance from a start/target to a cylinder
                           # surface; >= obstacles.margin, m
      duration: null       # s; null = 6 s + 1 s per metre of the longest start-target leg
    swap:                  # swap:SEED -- everyone to the antipode, through the centre
      radius: [2.0, 3.0]   # circle radius range, m (its min is raised to fit the spacing)
      altitude: [0.5, 2.0] # band both flight levels lie in, m
      level_gap: null      # nominal dz between the two levels; null = separation.half_height,
                           # so agents on different levels pass at the edge of the separation
                           # cylinder and agents on one level meet head-on, m
      level_jitter: 0.1    # the gap is drawn from level_gap +- this, m
      spacing: 1.0         # least distance between neighbours on the circle, m
      cylinders: [0, 1]    # count [min, max], clipped to obstacles.capacity
      cylinder_radius: [0.2, 0.5]   # m
      cylinder_height: [4.0, 10.0]  # m
      cylinder_offset: [0.3, 0.6]   # cylinder axis distance from the centre / circle radius
      clearance: 0.5       # least distance of the centre, a start or a target from a cylinder
                           # surface, m
      duration: null       # s; null = 6 s + 1 s per metre of the diameter
