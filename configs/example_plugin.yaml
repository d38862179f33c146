# A plugin model (examples/advection_diffusion.py) through model.factory, with a task of its
# own: bring the concentration along the channel as close to 0.3 as the two sources can
# (the inflow end stays near 0) from t = 10 s on, and hold it.
# Run from the repository root: soc run --config configs/example_plugin.yaml
model:
  factory: "examples.advection_diffusion:make_model"
  params: {n: 200}
horizon:
  steps: 150
noise:
  process_cov: 0.01
  measurement_cov: 0.0004
  initial_cov: 0.0
cost:
  target: 0.3
  hold_start: 10.0
  transient_weight: 0.0
  hold_weight: 1.0
  control_weight: 0.001
optimize:
  max_iter: 30
  ensemble_size: 20
identify:
  p: 40     # the Hankel window must cover the transport delay (p = q = 10 is refused)
  q: 40
design:
  output_weight: 1.0
  control_weight: 0.01
evaluate:
  runs: 500
  controllers: [closed_loop, open_loop, oracle]
