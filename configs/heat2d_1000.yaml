# heat2d at 10^6 states (make bench's --huge case): the 0.6 m plate on a 1000 x 1000 grid,
# 2 x 2 Gaussian heaters and 4 sensors at their centres, the edge x = L held at 150 F, the other
# edges insulated; dt = 1 s, 60 steps (60 s), W = V = I, 100 Monte Carlo runs. Task (heat2d's
# default cost): the whole plate at 150 +/- 3 F from 37.5 s to the end.
model:
  name: heat2d
  params:
    n: 1000             # points per side: n_x = 1,000,000
    dt: 1.0             # s (Douglas ADI is unconditionally stable)
    heaters_per_side: 2
    heater_sigma: 0.1   # m: four heaters 0.3 m apart flatten the plate
horizon:
  steps: 60
noise:
  process_cov: 0.25     # per 1 s step: the noise intensity of heat1d's W = I per 0.25 s step
  measurement_cov: 1.0
  initial_cov: 0.0      # known initial state: at n = 1000 (dt K/dx^2 ~ 4000) Douglas ADI keeps per-node
                        # white noise alive (checkerboards decay by ~1 - 2/a per step), so Sigma_0 = I would
                        # leave ~1 F of unphysical roughness whose maximum over 10^6 nodes exceeds any band
cost: {}
optimize:
  method: auto          # gauss_newton_nominal
  max_iter: 20
  ensemble_size: 10
  knot_spacing: 10      # 7 knots x 4 heaters = 28 parameters
  seed: 0
  tol: 0.1              # projected gradient (the cost is ~44 at the optimum; 0.017 at the 4th Jacobian):
                        # stops there instead of trying a step that lowers the cost by 1e-8 relative
identify:
  impulse: 0.01
  p: 6
  q: 6
  max_lag: 15           # TV-ERA reads lags <= p + q - 1 = 11 (the same ROM as with every lag); 4 more check
                        # it (Markov error); fewer model steps than auto's lags <= 24
  order: auto
  rank_tol: 1.0e-8
design:
  output_weight: 0.25   # 1/n_y
  control_weight: 0.01
  terminal_weight: 0.25
evaluate:
  runs: 100
  seed: 1
  controllers: [closed_loop, open_loop]
