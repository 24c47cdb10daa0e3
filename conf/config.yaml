# siglona: `python train.py +experiment=siglona` (see conf/experiment/), or
# `python train.py task=locomotion` to train the low-level controller.
defaults:
  - env: go2
  - robot: go2
  - policy: siglona
  - perception: sim50
  - algo: ppo
  - logger: default
  # last, so that a task can select its own policy / algo defaults (task/locomotion does)
  - task: siglona
  - _self_

seed: 0
# auto: CUDA where torch sees a GPU, else the CPU; or cpu, cuda, cuda:1
device: auto
# auto: the fastest form of every part that this device and policy allow (on a GPU: collection
# and update each one CUDA graph, Warp perception kernels, a bf16 update); eager: every part in
# its plain form, float32 (debugging). siglona/speed.py says what each part is.
speed: auto
# float32 matrix products on CUDA (torch.set_float32_matmul_precision): high = TF32 (Ampere and
# later, what cuDNN's convolutions use by default), highest = full float32. CPU runs ignore it.
matmul_precision: high
# name of the run directory and of the wandb run
run_name: ${task.name}
# a checkpoint to continue from (train.py resume=outputs/.../checkpoint.pt)
resume: null

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${run_name}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${run_name}_seed${seed}
  job:
    chdir: false
