# Batched MuJoCo Warp simulation.
num_envs: 4096
sync_free_reset: false  # partial resets without host reads: reset every step, merged by torch.where (opt-in: no gain on an H100, 0.89x collection at 8192 worlds)
masked_reset: false    # SigLoMa: the reset's object view and Sigma Point moments for the reset worlds only (Warp kernels whose other threads return at once; same values); for env.sync_free_reset, which resets every step; part of +speed=graphs (H100, 8192 worlds: collection 1.06x)
warp_perception: false  # SigLoMa: the step's object view (cloud in the camera frame, visible count) and Sigma Point moments over every world as the same Warp kernels, one pass over the cloud each (same values); part of +speed=graphs (H100, 8192 worlds: collection 1.03x, 0.608x and 0.613x of the raw physics)
sim:
  decimation: 4      # 0.005 s x 4 -> 50 Hz control
  nconmax: 16        # contacts per world
  njmax: 96          # constraint rows per world
  graph: true        # capture the decimation substeps as one CUDA graph
  compile_workers: -1  # threads compiling the kernels at start-up (-1: one per core on CUDA, serial on CPU)
  max_qvel: 1000.0
