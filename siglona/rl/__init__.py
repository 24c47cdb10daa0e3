"""Training: PPO (the algorithm), the trainer (collector, loop, logging, checkpoints), the CUDA
graphs of the rollout and the update, and the loggers."""
