# @package _global_
# No Hint: no hint waypoint and no path term in r_hint.
run_name: no_hint
task:
  reward:
    use_hint: false
