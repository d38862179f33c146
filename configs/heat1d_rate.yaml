# A rate weight on the heaters' moves (issue 19): heat1d_smoke's task plus
# cost.rate_weight R_d on u_k - u_{k-1}. The design takes it exactly by augmenting the ROM's state
# with the move applied last (docs/controllers.md, "The rate weight"): ROM-LQG and mpc feed back
# the command they applied, and the oracle does the same on the full order.
# `python bench/rate_task.py RUN_DIR --config configs/heat1d_rate.yaml` compares that design with
# one that ignores the rate weight, on the same noise.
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
  rate_weight: 0.5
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
  seed: 1
  controllers: [closed_loop, open_loop, oracle, mpc]
