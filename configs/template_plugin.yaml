# The template plugin (examples/template_plugin.py): a 1-D reaction-diffusion rod, 50 cells,
# 2 actuators, 3 sensors. Task (the model's default_cost): the whole rod at 1.0 +/- 0.1 from
# t = 4 s to the end. Copy both files to start your own; docs/your-simulator.md walks through them.
#   soc run --config configs/template_plugin.yaml
model:
  factory: "../examples/template_plugin.py:make_model"   # a file path is resolved beside this config
  params: {n: 50}
horizon:
  steps: 80                 # 8 s at dt = 0.1 s
noise:
  process_cov: 0.04         # W: std 0.2 on each actuator command (commands are ~1)
  measurement_cov: 1.0e-4   # V: std 0.01 on each sensor (the field is ~1)
cost:
  control_weight: 1.0e-4    # the default_cost's, repeated here to show the key (see docs/your-simulator.md)
optimize:
  max_iter: 30
  ensemble_size: 20
identify:
  p: 10
  q: 10
design:
  output_weight: 0.33       # ~ the task's weight per sensor: the state term is a mean over n_x
  terminal_weight: 0.33
  control_weight: 1.0e-4    # R = the task's control_weight (the oracle uses it too)
evaluate:
  runs: 500
  controllers: [closed_loop, open_loop, oracle]
