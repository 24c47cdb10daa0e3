# @package _global_
# The low-level controller (same as `task=locomotion`).
defaults:
  - override /task: locomotion
run_name: locomotion
