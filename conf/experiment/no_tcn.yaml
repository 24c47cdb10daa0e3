# @package _global_
# No TCN: no long-horizon encoder (short window + proprioception only).
run_name: no_tcn
policy:
  encoder: none
