# heat3d at 10^6 states (make bench's --huge case): the heat1d/heat2d physics in a 0.6 m cube on a
# 100 x 100 x 100 grid, 2 x 2 x 2 Gaussian heaters (one per octant) and 8 sensors at their
# centres, the face x = L held at 150 F, the other five faces insulated; dt = 1 s, 60 steps
# (60 s), 50 Monte Carlo runs per controller. Task (heat3d's default cost): the whole cube at
# 150 +/- 3 F from 37.5 s to the end. The model work is sized for make bench-huge's 10-minute target
# on 2 cores (docs/scale.md): 23,593 rollout-steps at ~11-12 ms each (32,621 before).
model:
  name: heat3d
  params:
    n: 100              # points per side: n_x = 1,000,000
    dt: 1.0             # s (3-D Douglas ADI is unconditionally stable)
horizon:
  steps: 60
noise:
  process_cov: 0.25     # per 1 s step: the noise intensity of heat1d's W = I per 0.25 s step
  measurement_cov: 1.0
  initial_cov: 0.0      # known initial state: at n = 100 (dt K/dx^2 ~ 40..100) 3-D Douglas keeps per-node
                        # white noise alive (checkerboards decay by ~1 - 3/a^2 per step), so Sigma_0 = I would
                        # leave ~1 F of unphysical roughness whose maximum over 10^6 nodes exceeds any band
cost: {}
optimize:
  method: auto          # gauss_newton_nominal
  max_iter: 20
  ensemble_size: 10
  knot_spacing: 20      # 4 knots x 8 heaters = 32 parameters
  seed: 0
  tol: 0.1              # projected gradient (the cost is ~73 at the optimum): stops at the 4th Jacobian
                        # instead of trying a step that lowers the cost by < 1e-5 relative
identify:
  impulse: 0.01
  p: 6
  q: 6
  max_lag: 15           # TV-ERA reads lags <= p + q - 1 = 11 (the same ROM as with every lag); 4 more check
                        # it (Markov error); 8,389 model steps instead of 12,088 (auto: lags <= 24)
  order: auto
  rank_tol: 1.0e-8
design:
  output_weight: 0.125  # 1/n_y
  control_weight: 0.01
  terminal_weight: 0.125
evaluate:
  runs: 50              # one 50-run block per controller: the open loop's cost std 42.5 gives a standard
                        # error 6.0 against a closed-loop gain of 42.5 (81.25 vs 123.7, 2026-12-20)
  seed: 1
  controllers: [closed_loop, open_loop]
