# heat1d with random initial profiles (issue 19, item 2 "initial spread"): Sigma_0 = F F' of
# 3 smooth profiles (the slab's first modes, 10 F each), the ROM filter starts with P_0 = T T',
# T the ROM's image of F measured by identify (3 more experiments). bench/initial_spread.py
# compares it with the filter started at design.initial_cov = 0 and with the full-order oracle.
model:
  name: heat1d
  params: {initial_profiles: 3, initial_profile_std: 10.0}
horizon:
  steps: 250
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: model    # Sigma_0 = F F' from the model's initial_spread()
cost: {}
optimize: {max_iter: 50, ensemble_size: 50, seed: 0}
identify: {impulse: 0.01, p: 15, q: 15, performance_outputs: {kind: pod, modes: 10}}
design: {output_weight: 0.0, control_weight: 0.01, terminal_weight: 0.0}
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
