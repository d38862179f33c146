# heat2d at 10^4 states: the heat1d physics on a 0.6 m square plate, 100 x 100 grid, 3 x 3
# Gaussian heaters and 9 sensors at the heater centres, the edge x = L held at 150 F, the other
# edges insulated; dt = 0.5 s, 120 steps (60 s), W = V = I, 1000 Monte Carlo runs. Task
# (heat2d's default cost): the whole plate at 150 +/- 3 F from 37.5 s to the end.
model:
  name: heat2d
  params:
    n: 100              # points per side: n_x = 10,000
    dt: 0.5             # s (Douglas ADI is unconditionally stable; 120 steps cover 60 s)
horizon:
  steps: 120
noise:
  process_cov: 0.5      # W = 0.5 I_9 per 0.5 s step: the noise intensity of heat1d's W = I per 0.25 s
  measurement_cov: 1.0  # V = I_9, added to the sensor readings
  initial_cov: 1.0      # Sigma_0 = 1 F^2 I
cost: {}                # heat2d's own: 150 F, hold window from 37.5 s, heaters in [0, 20], band 3 F
optimize:
  method: auto          # gauss_newton_nominal: one noise-free rollout per parameter
  max_iter: 30
  ensemble_size: 20
  knot_spacing: 10      # 13 knots x 9 heaters = 117 parameters
  seed: 0
identify:
  impulse: 0.01
  p: 10
  q: 10
  order: auto
  rank_tol: 1.0e-8
design:
  # The task weighs the mean square of all n_x states (weight 1 over the hold window) and
  # 0.01 ||u||^2; the ROM sees n_y = 9 sensors, so Q_y = 1/n_y per sensor and R = 0.01 carry
  # the task's own weights to the outputs.
  output_weight: 0.1111111111111111
  control_weight: 0.01
  terminal_weight: 0.1111111111111111
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop]   # the oracle (10^4 x 10^4 matrices) is refused at this size
# executor: local (the default). The models step a large batch on both cores themselves
# (SOC_MODEL_THREADS, docs/executors.md): 34.8 s here against 36.5 s with a pool of 2 processes.
