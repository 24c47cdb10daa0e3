# @package _global_
# No ASC: every episode starts from the uniform initial-state distribution.
run_name: no_asc
task:
  asc:
    enabled: false
