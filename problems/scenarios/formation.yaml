# yaml-language-server: $schema=../scenario.schema.json
# The paper's first experiment (docs/model.md, reference scenario 1): a line of agents takes off
# to 1 m and flies 6 m along x past a cylinder. The line generator makes it work for any Na.
# Needs obstacles.capacity >= 1.   cnmpc-gen simulate PROBLEM.yaml --scenario formation
duration: 15.0             # s
seed: 0                    # plant-noise seed
noise: {position: 0.01, velocity: 0.005, attitude: 0.001}
start:
  line: {center: [0, 0, 0], axis: [0, 1, 0], spacing: 0.5}
references:
  - at: 0.0                # take off to 1 m
    positions:
      line: {center: [0, 0, 1], axis: [0, 1, 0], spacing: 0.5}
  - at: 2.5                # fly 6 m along x, past the cylinder (from step k = 50 on)
    positions:
      line: {center: [6, 0, 1], axis: [0, 1, 0], spacing: 0.5}
obstacles:
  - {center: [3, 0, 1], radius: 0.8, height: 10}
