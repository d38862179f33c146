# controlgym's convection-diffusion-reaction PDE (linear, unstable: the reaction outgrows the
# diffusion at the two lowest wavenumbers) as a black box: 200 states, 8 actuators, 10 point
# sensors, dt = 0.1 s. Task: the environment's own (the model's default_cost()), regulate the
# initial pulse to 0 with its stage cost x' Q x + u' R u, Q = R = I (state_weight = Q n_x = 200:
# the state term is a mean over the states; control_weight = R = 1), and keep the whole field
# within +-0.1 from t = 2 s on. Needs the extra: pip install 'soc_cli[controlgym]'.
model:
  name: controlgym
  params:
    env: convection_diffusion_reaction
horizon:
  steps: 60                 # 6 s
noise:
  process_cov: 1.0e-4       # on the actuators (std 0.01)
  measurement_cov: 1.0e-4   # sensor std 0.01
  initial_cov: 0.0
cost:
  hold_start: 2.0
  transient_weight: 0.1
  hold_weight: 1.0
  band: 0.1
optimize:
  max_iter: 30
  ensemble_size: 20
identify:
  p: 10
  q: 10
design:
  output_weight: 20.0       # Q n_x / n_y: the task's weight per sensor
  control_weight: 1.0       # R: the task's (the oracle's R too)
  terminal_weight: 20.0
  weight_schedule: task
evaluate:
  runs: 500
  controllers: [closed_loop, open_loop, oracle]
