# torchrl loggers; wandb runs offline unless wandb_mode=online (or WANDB_MODE=online).
backends: [csv, wandb]
project: siglona
wandb_mode: offline
group: null
video_every: 0
