# Batched MuJoCo Warp simulation.
num_envs: 4096
sim:
  decimation: 4      # 0.005 s x 4 -> 50 Hz control
  nconmax: 16        # contacts per world
  njmax: 96          # constraint rows per world
  max_qvel: 1000.0
