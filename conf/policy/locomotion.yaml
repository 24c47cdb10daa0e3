# Low-level controller: MLP on the 5-frame proprioceptive history (SLR-style, no privileged input).
encoder: flat
actor_hidden: [512, 256, 128]
critic_hidden: [512, 256, 128]
activation: elu
distribution: normal
init_std: 1.0
normalize_obs: true
obs_keys:
  flat: [policy_obs]
  critic: [critic_obs]
