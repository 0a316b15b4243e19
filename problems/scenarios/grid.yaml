# yaml-language-server: $schema=../scenario.schema.json
# The formation's flight as a 2-D block (docs/performance.md): the agents start on a grid of
# ceil(sqrt(Na)) columns, 0.5 m apart, take off to 1 m and fly 6 m along x past the cylinder,
# keeping the grid. Every agent has up to 8 neighbours at the planning radius: 2-D crowding for
# large Na, beside the line formation.   --scenario grid   (any agents)
duration: 15.0             # s
start:
  grid: {center: [0, 0, 0], spacing: 0.5}
references:
  - at: 0.0                # take off to 1 m
    positions:
      grid: {center: [0, 0, 1], spacing: 0.5}
  - at: 2.5                # fly 6 m along x, past the cylinder
    positions:
      grid: {center: [6, 0, 1], spacing: 0.5}
obstacles:
  - {center: [3, 0, 1], radius: 0.8, height: 10}
