# yaml-language-server: $schema=../scenario.schema.json
# The paper's second experiment (docs/model.md, reference scenario 2): four agents hovering 1 m up on a circle
# of radius 2 m, each flying to its antipode. For agents = 4 only (explicit positions); the
# swap:SEED family generalises it to any Na.   --scenario crossing
duration: 10.0             # s
start:
  - [2, 0, 1]
  - [-2, 0, 1]
  - [0, 2, 1]
  - [0, -2, 1]
references:
  - at: 0.0
    positions:
      - [-2, 0, 1]
      - [2, 0, 1]
      - [0, -2, 1]
      - [0, 2, 1]
obstacles: []
