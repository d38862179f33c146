# A case where weighing the field matters: the paper's slab (5 heaters) read by 2 sensors at the
# slab's ends (x = 0, the insulated end, and x = 0.594 m, beside the 150 F Dirichlet end), far
# from where the field's error is. Sensor-weighted ROM-LQG (performance_outputs: null) pays
# 224.6 against the full-order oracle's 216.8; the performance outputs below pay 219.0 (72% of
# the gap closed), with design.weight_schedule: task 217.4 (92%), and with the sensor proxy
# dropped (output_weight: 0.0, terminal_weight: 0.0) 216.79 (100%: the oracle to 1e-7).
# 1000 runs, seed 1, evaluate.saturate false (compare with the unsaturated paper numbers).
model:
  name: heat1d
  params:
    sensor_nodes: [0, 99]   # heaters stay at nodes 10, 30, 50, 70, 90
horizon:
  steps: 250
noise:
  process_cov: 1.0
  measurement_cov: 1.0      # V = I_2
  initial_cov: 1.0
cost: {}                    # heat1d's own: 150 F, hold window from 37.5 s, heaters in [0, 20]
optimize:
  method: auto
  max_iter: 50
  ensemble_size: 50
  seed: 0
identify:
  impulse: 0.01
  p: 15
  q: 15
  order: auto
  rank_tol: 1.0e-8
  performance_outputs: {kind: pod, modes: 10}   # null: the sensor-weighted baseline
design:
  output_weight: 0.5        # 1 / n_y, as the paper config's 0.2 for 5 sensors
  control_weight: 0.01
  terminal_weight: 0.5
  weight_schedule: constant # task: Q_y on the task's own time profile
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
  saturate: false
