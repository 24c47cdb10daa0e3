# @package _global_
# Enc-MLP: the long window through an MLP instead of the TCN.
run_name: enc_mlp
policy:
  encoder: mlp
