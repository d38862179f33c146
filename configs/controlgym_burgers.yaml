# controlgym's viscous Burgers equation (nonlinear; the environment's own ETDRK4 scheme, batched
# over rollouts) as a black box, on 64 states with 8 actuators and 8 point sensors, dt = 0.05 s.
# Task: the environment's own (default_cost()), regulate the initial pulse to 0 with its stage
# cost x' Q x + u' R u, Q = R = I (state_weight = Q n_x = 64, control_weight = R = 1), the whole
# field within +-0.1 from t = 2.5 s on. Needs the extra: pip install 'soc_cli[controlgym]'.
model:
  name: controlgym
  params:
    env: burgers
    n_state: 64
    n_action: 8
    n_observation: 8
    integration_time: 0.005  # 10 ETDRK4 substeps per step (the default 0.001 takes 50; 2e-4 apart over 4 s)
horizon:
  steps: 80                 # 4 s
noise:
  process_cov: 0.01         # on the actuators (std 0.1)
  measurement_cov: 0.001    # sensor std 0.03
  initial_cov: 0.0
cost:
  hold_start: 2.5
  transient_weight: 0.1
  hold_weight: 1.0
  band: 0.1
optimize:
  max_iter: 30
  ensemble_size: 20
identify:
  p: 8
  q: 8
design:
  output_weight: 8.0        # Q n_x / n_y: the task's weight per sensor
  control_weight: 1.0       # R: the task's (the oracle's R too)
  terminal_weight: 8.0
  weight_schedule: task
evaluate:
  runs: 500
  controllers: [closed_loop, open_loop, oracle]
