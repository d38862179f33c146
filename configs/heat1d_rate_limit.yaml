# A rate limit on the heaters' moves (issue 19): heat1d_smoke's task plus cost.rate_limit, the
# largest |u_k - u_{k-1}| per step (the nominal's own moves reach 1.6). mpc holds it exactly by
# posing its QP in the moves' changes (docs/controllers.md, "Rate limits");
# that needs moves without bounds of their own, so the actuators do not saturate here
# (evaluate.saturate: false). summary.json gives each controller's rate_violation_fraction.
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
  rate_limit: 1.8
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
  output_weight: 0.2
  control_weight: 0.01
  terminal_weight: 0.2
evaluate:
  runs: 1000
  saturate: false
  seed: 1
  controllers: [closed_loop, open_loop, mpc]
