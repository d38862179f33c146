# Output constraints held by mpc (issue 19, target 5): the small heat1d (20 points, 40 steps,
# hold from 6 s), its task as heat1d_smoke.yaml, plus a bound on the performance outputs (heat1d's
# performance(x, u) = the five sensor temperatures): none below 148.5 F over the hold window.
# The bound binds: the nominal holds the sensors at ~150.2 F and the noise moves them by ~0.8 F.
# mpc holds it softly (an exact L1 penalty, solved as a box QP in the multipliers: always
# feasible), on its one-step prediction tightened by 3 standard deviations of the filter's
# prediction (evaluate.mpc.output_margin); ROM-LQG does not know the bound.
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
  performance_lower: 148.5          # every sensor temperature >= 148.5 F ...
  performance_bounds_window: hold   # ... over the hold window
optimize:
  method: auto
  max_iter: 30
  ensemble_size: 16
  seed: 0
identify:
  impulse: 0.01
  p: 6
  q: 6
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, mpc]
  mpc:
    output_margin: 3.0
