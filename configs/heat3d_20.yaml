# heat3d at 8,000 states: the heat1d/heat2d physics in a 0.6 m cube, 20 x 20 x 20 grid, 2 x 2 x 2
# Gaussian heaters (one per octant, at 1/4 and 3/4 of each side) and 8 sensors at the heater
# centres, the face x = L held at 150 F, the other five faces insulated; dt = 0.5 s, 120 steps
# (60 s), W = V = I, 500 Monte Carlo runs. Task (heat3d's default cost, heat2d's): the whole cube
# at 150 +/- 3 F from 37.5 s to the end.
model:
  name: heat3d
  params:
    n: 20               # points per side: n_x = 8,000; every other parameter is heat3d's default
    dt: 0.5             # s (3-D Douglas ADI is unconditionally stable; 120 steps cover 60 s)
horizon:
  steps: 120
noise:
  process_cov: 0.5      # W = 0.5 I_8 per 0.5 s step: the noise intensity of heat1d's W = I per 0.25 s
  measurement_cov: 1.0  # V = I_8, added to the sensor readings
  initial_cov: 1.0      # Sigma_0 = 1 F^2 I (at n = 20 the scheme damps per-node noise: a = 4 dt K/dx^2 <= 8)
cost: {}                # heat3d's own: 150 F, hold window from 37.5 s, heaters in [0, 20], band 3 F
optimize:
  method: auto          # gauss_newton_nominal: one noise-free rollout per parameter
  max_iter: 30
  ensemble_size: 20
  knot_spacing: 10      # 13 knots x 8 heaters = 104 parameters
  seed: 0
identify:
  impulse: 0.01
  p: 10
  q: 10
  order: auto
  rank_tol: 1.0e-8
design:
  # The task weighs the mean square of all n_x states (weight 1 over the hold window) and
  # 0.01 ||u||^2; the ROM sees n_y = 8 sensors, so Q_y = 1/n_y per sensor and R = 0.01 carry
  # the task's own weights to the outputs.
  output_weight: 0.125
  control_weight: 0.01
  terminal_weight: 0.125
evaluate:
  runs: 500
  seed: 1
  controllers: [closed_loop, open_loop]
