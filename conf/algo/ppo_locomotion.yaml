# rsl_rl-style PPO for the low-level controller: 24 steps per env, KL-adaptive learning rate.
defaults:
  - ppo
  - _self_
steps_per_env: 24
minibatch_size: 24576   # 4 minibatches of 4096 envs x 24 steps (rsl_rl's)
lr: 1.0e-3
kl_adaptive: true
entropy_coeff: 0.005
max_iterations: 800
save_every: 50
