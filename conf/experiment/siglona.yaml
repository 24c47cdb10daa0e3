# @package _global_
# SigLoMa, the full method (paper table 1, first row).
run_name: siglona
