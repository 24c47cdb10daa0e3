# CSV files (scalars; videos as mp4 under <run_dir>/videos) and a wandb run. WANDB_MODE in the
# environment, where set, decides wandb's mode; else wandb_mode below (null: wandb's default, online).
writers: [csv, wandb]
project: siglona
wandb_mode: offline   # offline, online, disabled or null
group: null
video_every: 200   # iterations between rollout videos (siglona task); 0: never
video_fps: 50      # frames per second of those videos (50: the policy rate, real time)
