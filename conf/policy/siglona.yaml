# Dual-horizon policy (paper section 3.4, table 6): TCN over the 5 Hz long window.
encoder: tcn          # tcn | mlp (Enc-MLP) | gru (Enc-GRU) | none (No TCN)
actor_hidden: [512, 256, 128]
critic_hidden: [512, 256, 128]
activation: elu
tcn:
  channels: [32, 32, 32]
  kernel_size: 5
  dropout: 0.1
  convs_per_block: 2
mlp_encoder_hidden: [128, 32]
short_encoder_hidden: []
gru:
  hidden_size: 32
  num_layers: 1
distribution: tanh_normal
init_std: 1.0
normalize_obs: true
obs_keys:
  proprio: proprio
  short: sigma_short
  long: sigma_long
  critic: [critic_obs]
  flat: [policy_obs]
