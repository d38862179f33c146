# controlgym's he1 (COMPleib helicopter, 4 states, 2 inputs, 1 sensor, 3 unstable modes up to
# |lambda| 1.69) stated as the benchmark states it: the model's default_cost() is the
# environment's H2 cost (its performance outputs z = C1 x + D12 u, sum over the 1000 stages of
# ||z||^2), its default_noise() the environment's noise (noise_cov on B1's disturbance channels,
# the sensors' D21 D21' plus the stated floor, x_0 ~ N(init_state, random_init_state_cov I)).
# The task is degenerate (D12 square and invertible: the inputs can cancel z while the unstable
# modes grow); the design and the oracle say so and use the stabilizing Riccati solution as
# their terminal weight. Another of the 37 linear systems: change model.params.env
# (bench/controlgym_table.py --soc runs twelve of them). Needs the extra: pip install 'soc_cli[controlgym]'.
model:
  name: controlgym
  params:
    env: he1
horizon:
  steps: 1000               # the environment's n_steps
cost: {}                    # the environment's own task (default_cost())
noise: {}                   # the environment's own noise (default_noise())
optimize:
  max_iter: 0               # the nominal of regulation to init_state = 0 is u = 0
  ensemble_size: 16         # members of the nominal's EnKF belief (4 collapse on psm: a singular innovation covariance)
identify:
  p: 40                     # lah (48 states, one sensor) needs 40: its slow modes outlast a 20-step window
  q: 40
design:
  measure_initial: true     # the filters take y_0 before u_0, as the exact TV-LQG does
evaluate:
  runs: 200
  controllers: [closed_loop, oracle]
