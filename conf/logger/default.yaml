# torchrl loggers; wandb runs offline unless wandb_mode=online (or WANDB_MODE=online).
backends: [csv, wandb]
project: siglona
wandb_mode: offline
group: null
video_every: 200   # iterations between rollout videos (siglona task); 0: never
