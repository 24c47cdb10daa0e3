# `python evaluate.py eval.checkpoints=[outputs/.../checkpoint.pt,...]`: paper table 1 (no
# argument: the shipped SigLoMa checkpoint).
# Perception at evaluation: perception=sim50 (training pipeline, default), kf5hz or raw5hz.
defaults:
  - config
  - _self_

run_name: eval
eval:
  checkpoints: [default]   # default: the shipped siglona/assets/siglona_policy.pt; else paths
  objects: [cuboid, apple, sugar, sphere, conditioner, shampoo, basket, box]
  runs: 3
  trials: 100
  seed: 0
  deterministic: true
  wandb_table: true
  controller: null    # low-level controller (null: the one each checkpoint was trained with)
  parallel_runs: true # the runs side by side in one env (runs x objects x trials worlds); false: one after another
  average_checkpoints: true # rows of one run at several checkpoints: also a row of their mean (± std across the checkpoints)
  average_seeds: true  # runs of one run name with several seeds: also a row across the seeds (mean ± std across seeds)
  progress_every: 50  # steps between progress lines on stdout (step/total, trials ended, seconds)
  controller_format: checkpoint  # torchscript: let eval.controller be a TorchScript module (runs its code; never taken from a checkpoint)

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}_${perception.mode}
