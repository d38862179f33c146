# A small, fast version of the paper's experiment for CI and first tries: 20 grid points,
# 40 steps (10 s), a short hold window. The whole pipeline runs in seconds.
model:
  name: heat1d
  params:
    n: 20
horizon:
  steps: 40
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: 1.0
cost:
  hold_start: 6.0
optimize:
  method: auto
  max_iter: 30
  ensemble_size: 16
  seed: 0
identify:
  impulse: 0.01
  p: 6
  q: 6
design:
  # The task weighs the mean square of all n_x states (weight 1 over the hold window) and
  # 0.01 ||u||^2; the ROM sees n_y sensors, so Q_y = 1/n_y per sensor and R = 0.01 carry the
  # task's own weights to the outputs (the oracle uses the same R).
  output_weight: 0.2
  control_weight: 0.01
  terminal_weight: 0.2
evaluate:
  runs: 200
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
