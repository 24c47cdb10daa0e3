# Batched MuJoCo Warp simulation.
num_envs: 4096
sync_free_reset: false  # partial resets without host reads: reset every step, merged by torch.where (opt-in: no gain on an H100, 0.89x collection at 8192 worlds)
reset_capacity: 0       # SigLoMa: the reset's object view and Sigma Points for at most this many reset worlds a step (more: all of them; same result); in a CUDA graph only with a torch that captures conditional nodes (not 2.11); 0: off
sim:
  decimation: 4      # 0.005 s x 4 -> 50 Hz control
  nconmax: 16        # contacts per world
  njmax: 96          # constraint rows per world
  graph: true        # capture the decimation substeps as one CUDA graph
  compile_workers: -1  # threads compiling the kernels at start-up (-1: one per core on CUDA, serial on CPU)
  max_qvel: 1000.0
