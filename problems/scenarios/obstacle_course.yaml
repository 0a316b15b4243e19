# yaml-language-server: $schema=../scenario.schema.json
# The paper's third experiment (docs/model.md, reference scenario 3): a line of agents 0.6 m apart flies 16 m
# along x through four cylinders (the paper: 6 agents; the line works for any Na).
# Needs obstacles.capacity >= 4.   --scenario obstacle_course
duration: 20.0             # s
start:
  line: {center: [0, 0, 1], axis: [0, 1, 0], spacing: 0.6}
references:
  - at: 0.0
    positions:
      line: {center: [16, 0, 1], axis: [0, 1, 0], spacing: 0.6}
obstacles:                 # vertical cylinders, 10 m tall, centred at z = 1
  - {center: [4, 0.5, 1], radius: 0.6, height: 10}
  - {center: [7, -0.9, 1], radius: 0.7, height: 10}
  - {center: [10, 0.4, 1], radius: 0.9, height: 10}
  - {center: [13, -0.5, 1], radius: 0.5, height: 10}
