# The paper's experiment with the paper's own optimizer (Algorithm 1): fixed-step gradient
# descent on every control variable (N n_u = 1250), forward differences with h = fd_step.
# The reference for the default (L-BFGS-B on knots every 10 steps); expect ~30 s per iteration
# on 2 cores. Everything else as configs/heat1d_paper.yaml.
model:
  name: heat1d
horizon:
  steps: 250
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: 1.0
optimize:
  method: gd
  max_iter: 100
  ensemble_size: 50
  seed: 0
  step_size: 5.0e-4     # alpha: about 1/(largest Hessian eigenvalue) of this cost
  tol: 1.0e-3
identify:
  impulse: 0.01
  p: 15
  q: 15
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
