# PPO, paper table 6: 4096 envs x 8 steps = 32768 per batch, 4 minibatches of 8192, 5 epochs.
steps_per_env: 8
num_minibatches: 4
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
compile: null       # torch.compile the loss (forward + backward) of each minibatch and GAE's critic calls; null: on for CUDA
                    # (non-recurrent policies; 1.87x per SigLoMa PPO iteration on an H200), off on CPU
compile_mode: null  # null: reduce-overhead (CUDA graphs) on CUDA, default on CPU
compile_policy: false    # torch.compile the collector's policy call (torchrl Collector(compile_policy=))
cudagraph_policy: false  # capture it as a CUDA graph (Collector(cudagraph_policy=); CUDA only; H100, 8192 worlds: collection 1.01x, PPO iteration 0.93x)
cudagraph_rollout: false  # the whole batch (policy, env step, partial reset, physics) as one CUDA graph (siglona.rl.graphed; CUDA; needs env.sync_free_reset=true; part of +speed=graphs)
cudagraph_update: false  # the update (GAE, every epoch and minibatch) as one CUDA graph (siglona.rl.update_graph; CUDA; needs the compiled loss; part of +speed=graphs: H100, 8192 worlds, PPO iteration 2.06x the rollout graph alone)
amp: null           # bf16: the update's loss forward under torch.autocast(bfloat16) (opt-in, part of +speed=graphs; with the update graph, 8192 worlds: PPO iteration 1.16x on an H100, 1.13x on an H200; without it, H100: 0.94x)
