# The band as a chance constraint on a 2-D plate whose heaters can only heat (docs/controllers.md
# "Requirements as probabilities"): heat2d_20.yaml (20 x 20 grid, 400 states, 3 x 3 heaters in
# [0, 20], 9 sensors, the edge x = L held at 150 F) with cost.band_probability. The edge holds the
# plate near the target, so the nominal needs little heating in the hold; the heaters cannot
# cool, the clipped ROM-LQG is biased hot, and a plan on the target itself misses the band far
# more often than p allows. soc run replans the nominal with a planning offset in rounds.
model:
  name: heat2d
  params:
    n: 20
horizon:
  steps: 250
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: 1.0
cost:
  band: 2.2             # heat2d's own task (150 F from 37.5 s, heaters in [0, 20]) in a band of 2.2 F
  band_probability: 0.8 # planned on the target itself, the clipped ROM-LQG is in band in 63 % of runs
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
  order: auto
  rank_tol: 1.0e-8
  # 40 modes, not heat1d's 10: the in-band share is a max over 400 states, and the field outside
  # 10 modes (7 % of the spread at the worst states) made the prediction 79.6 % against 63.0 %
  # measured; with 40 modes it predicts 62.7 %
  performance_outputs: {kind: pod, modes: 40}
design:
  output_weight: 0.1111111111111111
  control_weight: 0.01
  terminal_weight: 0.1111111111111111
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop]
