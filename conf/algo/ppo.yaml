# PPO, paper table 6: 4096 envs x 8 steps = 32768 per batch, minibatches of 8192, 5 epochs.
steps_per_env: 8
minibatch_size: 8192    # samples per gradient step (all GPUs): 4 a batch at 4096 envs, 16 at 16384
epochs: 5
lr: 3.0e-4
gamma: 0.99
lmbda: 0.95
clip_epsilon: 0.2
entropy_coeff: 0.01
critic_coeff: 1.0
loss_critic_type: l2
clip_value: 0.2
normalize_advantage: true
max_grad_norm: 1.0
kl_adaptive: false
desired_kl: 0.01
lr_min: 1.0e-5
lr_max: 1.0e-2
max_iterations: 10000
max_minutes: null
deadline: null      # Unix time at which to stop (wall-clock limit of a job)
save_every: 100
keep_every: null    # also keep checkpoint_it<N>.pt every N iterations (equal-budget comparisons)
log_every: 1
