# The smoke pipeline (configs/heat1d_smoke.yaml's settings) on a simulator in another language:
# examples/heat1d_c, the built-in heat1d's scheme in C, run as a child process that speaks soc's
# stdin/stdout protocol (docs/models.md "The protocol (version 1)"). Build it first: `make examples`.
# Its nominal cost, Markov parameters and gains equal the built-in's (tests/test_subprocess_model.py).
# Run from anywhere: soc run --config configs/example_subprocess.yaml
model:
  command: ["../examples/heat1d_c/heat1d"]   # relative to this file's directory
  params:
    n: 20
  timeout_s: 30
horizon:
  steps: 40
noise:
  process_cov: 1.0
  measurement_cov: 1.0
  initial_cov: 1.0
cost:
  hold_start: 6.0
optimize:
  method: auto
  max_iter: 30
  ensemble_size: 16
  seed: 0
identify:
  impulse: 0.01
  p: 6
  q: 6
design:
  output_weight: 0.2
  control_weight: 0.01
  terminal_weight: 0.2
evaluate:
  runs: 200
  seed: 1
  controllers: [closed_loop, open_loop, oracle]
