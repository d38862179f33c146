# Tracking a time-varying reference of performance outputs (issue 19, target 3): heat1d's five
# sensor temperatures (heat1d's performance(x, u) = the noise-free sensor temperatures) follow
# a ramp from 100 F to 150 F over 30 s, then hold 150 F to the end (62.5 s), from a time table
# interpolated to the steps. The task is stated on z alone (state_weight left out = 0): the
# optimize stage plans on z, identify measures z's Markov parameters from the same impulse
# experiments, the design's Q, R come from C_z (no hand-kept weight), and "in band" is every
# sensor within 3 F of its reference over the hold window (t >= 30 s).
model:
  name: heat1d
horizon:
  steps: 250
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: 1.0
cost:
  performance_weight: 1.0
  # [t, z_1 .. z_5]: the ramp, then the hold. Sensors 4 and 5 (x = 0.42 and 0.54 m) sit near the
  # edge held at 150 F, which heats them faster than a straight ramp (the heaters cannot cool):
  # their references follow that edge's pull (read off a first plan, plus 1 and 2 F so that
  # their heaters stay on and can act both ways), the others a straight
  # ramp from 100 F to 150 F over 30 s; every reference holds 150 F from 30 s.
  performance_target:
    - [0, 100.00, 100.00, 100.00, 100.00, 100.00]
    - [0.5, 100.83, 100.83, 100.83, 101.80, 111.00]
    - [1, 101.67, 101.67, 101.67, 102.70, 119.30]
    - [1.5, 102.50, 102.50, 102.50, 103.50, 124.50]
    - [2, 103.33, 103.33, 103.33, 104.30, 127.80]
    - [2.5, 104.17, 104.17, 104.17, 105.20, 130.10]
    - [3, 105.00, 105.00, 105.00, 106.20, 131.80]
    - [4, 106.67, 106.67, 106.67, 109.20, 134.20]
    - [5, 108.33, 108.33, 108.33, 111.90, 135.90]
    - [6, 110.00, 110.00, 110.00, 114.30, 137.20]
    - [8, 113.33, 113.33, 113.33, 118.30, 139.10]
    - [10, 116.67, 116.67, 116.67, 121.60, 140.40]
    - [12.5, 120.83, 120.83, 120.83, 125.30, 141.80]
    - [15, 125.00, 125.00, 125.00, 128.60, 143.00]
    - [20, 133.33, 133.33, 133.33, 134.90, 145.20]
    - [25, 141.67, 141.67, 141.67, 142.70, 148.50]
    - [30, 150.00, 150.00, 150.00, 150.00, 150.00]
    - [62.5, 150.00, 150.00, 150.00, 150.00, 150.00]
  hold_start: 30.0
  transient_weight: 1.0
  hold_weight: 1.0
  control_weight: 0.01
  covariance_weight: 0.0
  band: 3.0
optimize:
  method: auto
  max_iter: 30
  ensemble_size: 30
  seed: 0
  knot_spacing: 2          # a knot every 0.5 s: the nominal follows the ramp closely
identify:
  impulse: 0.01
  p: 15
  q: 15
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
