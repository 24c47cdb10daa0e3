# Training perception: true Sigma Points at 50 Hz with sim-to-real noise and blind-spot drift.
mode: sim50
sigma:
  alpha_range: [1.0, 1.5]
  min_visible: 10
noise:
  enabled: true
  scale_std: 0.1
  rot_std: 0.1
  noise_per: frame
  max_delay_s: 0.05
  drop_prob: 0.05
  refresh_steps: [1, 2]
blind_spot:
  enabled: true
  sigma: 0.01
  d_max: 0.10
measurement:
  period: 10
  latency: 10
  random_phase: true
history:
  short_len: 5
  long_len: 10
  long_stride: 10
  pad: zero
