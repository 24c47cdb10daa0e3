# @package _global_
# Every opt-in speed option of a SigLoMa run on one CUDA GPU: `python train.py +experiment=siglona +speed=graphs`.
# The task's reset and controller step and the noise, blind-spot and history transforms compiled,
# partial resets without host reads, and both CUDA graphs: the collection of a batch
# (algo.cudagraph_rollout, siglona/graphed.py) and the update (algo.cudagraph_update,
# siglona/update_graph.py). 8192 worlds, PPO iteration: H100, thirty-eighth session, commit 8f8c448,
# 2.89x the defaults (4.69e5 against 1.62e5 env-steps/s); H200, thirty-ninth session, commit
# 259de74, 5.42e5 (6.11e5 with algo.amp=bf16 added; README). CUDA only; not for Enc-GRU.
task:
  compile_reset: true
  compile_controller: true
perception:
  noise:
    compile: true
  blind_spot:
    compile: true
  history:
    compile: true
env:
  sync_free_reset: true
algo:
  cudagraph_rollout: true
  cudagraph_update: true
