# A region task on a 2-D field (issue 19, target 2): heat2d on a 20 x 20 grid (400 states), the
# task weighs only the square region [0, 0.2] x [0, 0.2] m (the corner at the insulated edges,
# around one heater; model.params.regions defines it, cost.state_weight names it): its mean
# square error to 150 F over the hold window. The success metric is the region's: every node of
# the region within 150 +/- 3 F over the hold window. The ROM carries the field through 10 POD
# performance outputs, so the design weighs the region through U' diag(q) U (docs/config.md).
model:
  name: heat2d
  params:
    n: 20
    regions:
      corner: [0.0, 0.2, 0.0, 0.2]
horizon:
  steps: 250
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: 1.0
cost:
  state_weight: corner
optimize:
  method: auto
  max_iter: 30
  ensemble_size: 30
  knot_spacing: 20
  seed: 0
identify:
  impulse: 0.01
  p: 15
  q: 15
  performance_outputs: {kind: pod, modes: 10}
evaluate:
  runs: 500
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
