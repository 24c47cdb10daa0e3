# Slurm sweeps through hydra-submitit-launcher (pip install -e '.[cluster]'):
#   python train.py -m hydra/launcher=slurm +experiment=siglona,no_hint seed=0,1,2
# One job per run, one GPU each; edit partition / account for your cluster.
defaults:
  - submitit_slurm

timeout_min: 720
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 16
mem_gb: 64
partition: null
account: null
name: siglona
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
