# The heat1d physics on a 0.6 m square plate (model heat2d, docs/models.md "heat2d"): 20 x 20 grid
# (400 states), 3 x 3 Gaussian heaters and 9 sensors at the heater centres, the edge x = L held
# at 150 F, the other edges insulated, dt = 0.25 s, 250 steps (62.5 s), W = V = I, 1000 Monte
# Carlo runs. Task (heat2d's default cost): the whole plate at 150 +/- 3 F from 37.5 s to 62.5 s.
model:
  name: heat2d
  params:
    n: 20               # points per side; every other parameter is heat2d's default
horizon:
  steps: 250
noise:
  process_cov: 1.0      # W = I_9, added to the heater inputs
  measurement_cov: 1.0  # V = I_9, added to the sensor readings
  initial_cov: 1.0      # Sigma_0 = 1 F^2 I
cost: {}                # heat2d's own: 150 F, hold window from 37.5 s, heaters in [0, 20], band 3 F
optimize:
  method: auto          # gauss_newton_nominal
  max_iter: 30          # gauss_newton_nominal converges in 4
  ensemble_size: 30
  knot_spacing: 20      # 13 knots x 9 heaters = 117 parameters
  seed: 0
identify:
  impulse: 0.01
  p: 15
  q: 15
  order: auto
  rank_tol: 1.0e-8
design:
  # The task weighs the mean square of all n_x states (weight 1 over the hold window) and
  # 0.01 ||u||^2; the ROM sees n_y = 9 sensors, so Q_y = 1/n_y per sensor and R = 0.01 carry
  # the task's own weights to the outputs (the oracle uses the same R).
  output_weight: 0.1111111111111111
  control_weight: 0.01
  terminal_weight: 0.1111111111111111
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
