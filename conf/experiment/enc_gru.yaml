# @package _global_
# Enc-GRU: a recurrent GRU over the Sigma Points, hidden state carried across steps.
run_name: enc_gru
policy:
  encoder: gru
