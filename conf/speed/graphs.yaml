# @package _global_
# Every opt-in speed option of a SigLoMa run on one CUDA GPU: `python train.py +experiment=siglona +speed=graphs`.
# The task's reset and controller step and the noise, blind-spot and history transforms compiled,
# partial resets without host reads whose view and Sigma Points skip the worlds not reset
# (env.masked_reset), both CUDA graphs: the collection of a batch (algo.cudagraph_rollout,
# siglona/graphed.py) and the update (algo.cudagraph_update, siglona/update_graph.py), and the
# update's loss forward in bf16 (algo.amp; `algo.amp=null` for float32). 8192 worlds, one H100,
# forty-second session, commit 0cb85f3 (README): PPO iteration 6.01e5 env-steps/s (5.18e5 in
# float32, 5.06e5 without env.masked_reset), collection 0.599x of the raw physics; a training run
# with this preset reached the success rate of a float32 run (38th session) at equal steps.
# CUDA only; not for Enc-GRU.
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
  masked_reset: true
algo:
  cudagraph_rollout: true
  cudagraph_update: true
  amp: bf16
