# yaml-language-server: $schema=problem.schema.json
# Formation past a cylinder: the benchmark of Lindqvist et al. (IFAC 2020), scenario 1 of
# docs/model.md ("Reference scenarios").
#
# This file writes out EVERY key with its default value, so it doubles as a template: copy it,
# change what you need, and delete the rest (a missing key takes the default shown here).
# The full key reference is docs/problem-file.md. Any key can also be changed on the command line
# without editing the file, e.g.  --set agents=9  --set solver.max_time_ms=null
#
# Units: metres, seconds, radians; thrust T is a mass-normalised acceleration (m/s^2).

name: formation            # letters, digits, _; names the generated crate
agents: 4                  # Na; the benchmark sweeps Na = 2..9 (--set agents=N)

horizon:
  N: 30                    # prediction steps (30 * 0.05 s = 1.5 s look-ahead)
  ts: 0.05                 # sampling time = forward-Euler step = controller period, s

# Per-agent model, state x = [px, py, pz, vx, vy, vz, phi, theta], input u = [T, phi_ref, theta_ref]:
#   p' = v,  v' = R(phi, theta) [0, 0, T] - [0, 0, g] - diag(damping) v,
#   phi' = (K_phi phi_ref - phi) / tau_phi,  theta' = (K_theta theta_ref - theta) / tau_theta
model:
  g: 9.82                  # gravity, m/s^2
  tau_phi: 0.5             # roll time constant, s
  tau_theta: 0.5           # pitch time constant, s
  K_phi: 1.0               # roll gain
  K_theta: 1.0             # pitch gain
  damping: [0.1, 0.1, 0.2] # linear drag [Ax, Ay, Az], 1/s

# Diagonal weights of the stage cost |x_ref - x|^2_Qx + |u_ref - u|^2_Qu + |u - u_prev|^2_Qdu.
weights:
  #    px py pz  vx vy vz phi theta
  Qx: [5, 5, 20, 3, 3, 3, 8, 8]
  #    T  phi_ref theta_ref
  Qu: [5, 10, 10]
  Qdu: [10, 25, 25]        # penalises input changes between steps (and against u_prev)
  Qn: null                 # terminal weight at j = N; null = same as Qx

inputs:
  #     T     phi_ref  theta_ref
  min: [5.0,  -0.4,    -0.4]   # hard box, enforced by projection
  max: [13.5,  0.4,     0.4]
  rate_max: [0.07, 0.07]       # largest change of phi_ref, theta_ref per step (penalised), rad
  reference: null              # u_ref; null = hover [g, 0, 0]

# Agents i and l must not come closer than r_safety horizontally while within half_height
# vertically (a cylinder around each agent); penalised at every predicted state.
separation:
  r_safety: 0.4            # m
  half_height: 1.0         # L, m
  margin: 0.1              # back-off the controller plans with (r_safety + margin) against
                           # plant noise; the paper: 0.0. m
  vertical_margin: 0.1     # back-off of the vertical edge (plans with L + vertical_margin)
                           # for pairs passing one above the other; the paper: 0.0. m
  soft_weight: null        # null = hard margins. A number W = soft margins (opt-in, docs/solver.md):
                           # only hard_share of the margins stays a hard constraint, the rest of
                           # the planning cylinder costs W per metre of depth. Converges in the
                           # dense formation, but PANOC can stop early at the price's steep
                           # corner (a stale plan), so not shipped
  hard_share: 0.4          # soft margins only: share of both margins kept as a hard constraint
  soft_smoothing: 0.01     # soft margins only: depth (m) below which the price is quadratic
  recovery: null           # null = fixed margins. 0.5 = adaptive margins (opt-in): a pair the
                           # noise pushed inside the planning cylinder wins the margins back at
                           # this share of the vehicles' best effort, and pairs whose set-points
                           # lie inside the margins keep slack (docs/solver.md); not with
                           # soft_weight
  target_share: 1.0        # adaptive margins only: pairs whose set-points lie inside the
                           # margins plan with this share of the clearance they leave

obstacles:
  capacity: 1              # obstacle slots in the run-time parameter (fixed at build time)
  margin: 0.1              # added to every active obstacle radius when planning (paper: 0.0), m

# Outer loop around PANOC. These are cnmpc-gen's recommended settings; the paper's are
# method: penalty, scaling: none, initial_penalty: 10, max_outer_iterations: 4,
# max_inner_iterations: 500, no dual warm start, unreachable_ratio: null, margins 0 (the schema
# defaults, and the `paper` configuration of `cnmpc-gen bench`). See docs/solver.md for why.
solver:
  method: alm              # penalty (the paper) | alm (augmented Lagrangian)
  initial_penalty: 1000.0  # c0 (the paper: 10)
  penalty_update_factor: 10.0
  max_penalty: 1.0e6       # cap on c; null = none (the paper)
  max_outer_iterations: 10
  max_inner_iterations: 150    # PANOC iterations per inner problem (the paper: 500)
  max_gradient_evaluations: null # work budget per solve (gradient evaluations); null = none
  tolerance: 1.0e-4            # PANOC fixed-point residual
  initial_tolerance: null      # tolerance of the first inner problem; null = tolerance
  stationarity_tolerance: null # also need ||r||_inf / gamma below this to stop; null = off
  cap_stationarity_tolerance: null # the same at the penalty cap only; null = off
  infeasibility_tolerance: 1.0e-3  # a term is met when its depth (m; rad of rate excess) is at most this
  lbfgs_memory: 10
  max_time_ms: 50.0        # per solve (= ts); null = no limit (honest benchmark max times)
  threads: null            # solver threads; null = by size (2 from 40 agents on 2 cores)
  scaling: normalized      # none (the paper) | normalized (scale the constraint families alike)
  warm_start_duals: true   # start each solve from the previous multipliers and penalty
  unreachable_ratio: 0.9   # a violated term a penalty increase shrank by less than 10 % is
                           # unreachable (fixed by x0): it stops counting; null = never

# Disturbance observer for offset-free tracking (docs/model.md, "Offset-free tracking"): a
# Kalman filter per agent and axis on the one-step velocity residual estimates a constant
# acceleration offset d (wind, drag and thrust mismatch); d goes into p's disturbance block and
# the MPC tracks the attitude and thrust that hold still against it. Off: d = 0 is sent.
estimator:
  enabled: false           # run it in closed loops (simulate, campaigns); the crate always has it
  disturbance_std: 0.015   # random-walk std of d per step, m/s^2: the filter's speed (~0.5 s)
  residual_std: 0.15       # std of the one-step residual, m/s^2 (velocity noise * sqrt(2) / ts)
  initial_std: 1.0         # std of d before the first update, m/s^2
  limit: 3.0               # |d| per axis is clamped to this, m/s^2

reference:
  kind: setpoint           # setpoint: one x_ref per agent | trajectory: a window per stage

server:
  ip: 127.0.0.1            # IPv4/IPv6 literal to bind; 0.0.0.0 to listen on all interfaces
  port: 8333
  max_request_bytes: null  # bytes; null = by size: room for a Run with p, a guess and
                           # multipliers (1 MiB up to ~40 agents, 16.9 MB at 200)
  read_timeout_ms: 5000
  token: null              # shared secret clients must send; null = none

# Closed-loop simulation (docs/model.md, reference scenario 1). Agent i = 0..Na-1 starts at rest at
# (0, y_i, 0) with y_i = 0.5 (i - (Na - 1) / 2): a line centred on the y axis, so the same file
# works for any --set agents=N.
scenario:
  duration: 15.0           # s
  seed: 0                  # noise seed: runs are reproducible
  noise:                   # standard deviations of the Gaussian plant noise per step
    position: 0.01         # m
    velocity: 0.005        # m/s
    attitude: 0.001        # rad
  start:
    line: {center: [0, 0, 0], axis: [0, 1, 0], spacing: 0.5}
  references:
    - at: 0.0              # take off to 1 m
      positions:
        line: {center: [0, 0, 1], axis: [0, 1, 0], spacing: 0.5}
    - at: 2.5              # fly 6 m along x, past the cylinder (from step k = 50 on)
      positions:
        line: {center: [6, 0, 1], axis: [0, 1, 0], spacing: 0.5}
  obstacles:               # at most obstacles.capacity of them
    - {center: [3, 0, 1], radius: 0.8, height: 10}
  outer_iterations: null   # null = solver.max_outer_iterations
