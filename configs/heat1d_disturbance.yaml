# Disturbances not at the actuators: the paper's slab with a distributed heat-flux disturbance
# through 4 channels (broad Gaussians centred at (i + 1/2) L / 4, between the heaters), not
# process noise on the heater inputs. noise.process_cov is then 4x4 (one variance per channel);
# identify measures the disturbance's own Markov parameters (n_w more impulse experiments per
# step) and the ROM's Kalman filter uses B_w W B_w'. bench/disturbance.py compares the ROM-LQG
# with the full-order oracle and with designs that pretend the noise enters at the heaters.
model:
  name: heat1d
  params:
    disturbance_channels: 4
    disturbance_sigma: 0.05   # m
    disturbance_peak: 1.0     # F/s per unit of w
horizon:
  steps: 250
noise:
  process_cov: 4.0      # W = 4 I_4 on the disturbance channels (n_w = 4)
  measurement_cov: 0.25 # V = 0.25 I_5 on the sensors
  initial_cov: 0.0
cost: {}                # heat1d's own: 150 F, hold window from 37.5 s, heaters in [0, 20]
optimize:
  max_iter: 50
  ensemble_size: 50
  seed: 0
identify:
  impulse: 0.01
  p: 15
  q: 15
  performance_outputs: {kind: pod, modes: 10}
design:
  output_weight: 0.0
  control_weight: 0.01
  terminal_weight: 0.0
evaluate:
  runs: 1000
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
