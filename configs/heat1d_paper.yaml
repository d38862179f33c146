# The paper's experiment (Yu, Rafieisakhaei, Chakravorty, Sec. IV): a 1-D nonlinear heat slab,
# 100 grid points, 5 heaters and 5 sensors, dt = 0.25 s, 250 steps (62.5 s), ROM order ~20,
# W = V = I, 1000 Monte Carlo runs. Task: the whole field at 150 +/- 3 F from 37.5 s to 62.5 s.
model:
  name: heat1d
  params: {}            # the paper's slab: see README "heat1d" for every parameter
horizon:
  steps: 250
noise:
  process_cov: 1.0      # W = I_5, added to the heater inputs
  measurement_cov: 1.0  # V = I_5, added to the sensor readings
  initial_cov: 1.0      # Sigma_0 = 1 F^2 I
cost: {}                # heat1d's own: 150 F, hold window from 37.5 s, heaters in [0, 20]
optimize:
  method: auto          # gauss_newton_nominal; gauss_newton (exact EnKF Jacobian) and gd (the paper's Algorithm 1) are references
  max_iter: 50
  ensemble_size: 50
  seed: 0
identify:
  impulse: 0.01
  p: 15
  q: 15
  order: auto
  rank_tol: 1.0e-8
design:
  # The task weighs the mean square of all n_x states (weight 1 over the hold window) and
  # 0.01 ||u||^2; the ROM sees n_y sensors, so Q_y = 1/n_y per sensor and R = 0.01 carry the
  # task's own weights to the outputs (the oracle uses the same R).
  output_weight: 0.2
  control_weight: 0.01
  terminal_weight: 0.2
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
