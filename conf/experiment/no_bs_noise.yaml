# @package _global_
# No BS-Noise (real-world ablation of paper section 4.2): trained without blind-spot drift.
run_name: no_bs_noise
perception:
  blind_spot:
    enabled: false
