# The paper's experiment (Yu, Rafieisakhaei, Chakravorty, Sec. IV): a 1-D nonlinear heat slab,
# 100 grid points, 5 heaters and 5 sensors, dt = 0.25 s, 250 steps (62.5 s), ROM order ~20,
# W = V = I, 1000 Monte Carlo runs. Task: the whole field at 150 +/- 3 F from 37.5 s to 62.5 s.
model:
  name: heat1d
  params: {}            # the paper's slab: see docs/models.md "heat1d" for every parameter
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
  p: auto
  q: auto
  order: auto
  rank_tol: 1.0e-8
  # Identify the field too: z = 10 POD coefficients of the experiments' snapshots, weighed in
  # the LQR by the task's own state weight (the filter still reads the 5 sensors only). null =
  # the paper's sensors-only ROM.
  performance_outputs: {kind: pod, modes: 10}
design:
  # The task weighs the mean square of all n_x states (0.01 before the hold window, 1 in it) and
  # 0.01 ||u||^2. The performance outputs carry that weight to the ROM exactly, so the sensors
  # get none (output_weight 0). Without performance outputs (the paper's ROM), use
  # output_weight = terminal_weight = 1/n_y = 0.2 and weight_schedule: task.
  output_weight: 0.0
  control_weight: 0.01
  terminal_weight: 0.0
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, mpc, open_loop, oracle]
  # saturate: auto (the default) clips the heaters to [0, 20]; false = the paper's heaters that can cool
