# @package _global_
# Every opt-in speed option of a SigLoMa run on one CUDA GPU: `python train.py +experiment=siglona +speed=graphs`.
# The task's reset and controller step and the noise, blind-spot and history transforms compiled,
# partial resets without host reads whose view and Sigma Points skip the worlds not reset
# (env.masked_reset), the step's view and Sigma Point moments as Warp kernels, one pass over the
# cloud each (env.warp_perception), both CUDA graphs: the collection of a batch
# (algo.cudagraph_rollout, siglona/graphed.py) and the update (algo.cudagraph_update,
# siglona/update_graph.py), and the update's loss forward in bf16 (algo.amp; `algo.amp=null` for
# float32). 8192 worlds, one H200, forty-sixth session, commit 15b024b (README): collection 0.6188x
# of the raw physics, PPO iteration 6.285e5 env-steps/s, in the table's process over 1024-16384
# worlds. One H100, forty-fourth session, commit f10a457: collection 0.6127x, 0.6104x, 0.6074x and
# 0.6073x of the raw physics in four processes, PPO iteration 6.10e5-6.11e5 env-steps/s
# (5.23e5-5.24e5 with algo.amp=null); forty-third session, 17f41f3: 0.608x
# and 0.613x (0.595x and 0.592x without env.warp_perception); a training run with this preset
# learned as the runs before it did. CUDA only; not for Enc-GRU.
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
  warp_perception: true
algo:
  cudagraph_rollout: true
  cudagraph_update: true
  amp: bf16
  # the collector's policy call through torch.compile, as the bench's `_compile` rows that the
  # figures above come from run it (training ran it eagerly before the forty-sixth session: 0.6024x
  # in one process on an H100, forty-third session)
  compile_policy: true
