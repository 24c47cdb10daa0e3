# Training perception: true Sigma Points at 50 Hz with sim-to-real noise and blind-spot drift.
mode: sim50
sigma:
  alpha_range: [1.0, 1.5]
  min_visible: 10
  compile: null    # torch.compile the Sigma Point computation (fused kernels; compiles at start-up); null: on for CUDA
noise:
  enabled: true
  scale_std: 0.1
  rot_std: 0.1
  noise_per: frame
  max_delay_s: 0.05
  drop_prob: 0.05
  refresh_steps: [1, 2]
  compile: false   # torch.compile the noise step (opt-in; timed only with the others of +speed=graphs)
blind_spot:
  enabled: true
  sigma: 0.01
  d_max: 0.10
  compile: false   # torch.compile the blind-spot step (opt-in; timed only with the others of +speed=graphs)
measurement:
  period: 10
  latency: 10
  random_phase: true
history:
  short_len: 5
  long_len: 10
  long_stride: 10
  pad: zero
  compile: false   # torch.compile the history's step and reset (opt-in; timed only with the others of +speed=graphs)
