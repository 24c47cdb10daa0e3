# SigLoMa loco-manipulation (paper section 3, tables 3, 5, 6).
name: siglona
episode_s: 6.0            # 300 policy steps
success_hold_s: 1.0
success_end: truncate     # success held 1 s ends the episode, bootstrapped like a time limit (terminate: value 0)
stagger_start: true      # first episode of each world: random length, not counted (no timeout bursts)
action_clip: [0.5, 0.5, 0.5, 0.5235987755982988]  # v_x, v_y, w_z, pitch (pi/6)
action_bound_scale: 1.5   # the policy's bounded distribution spans 1.5 x the clip (r_limit)
base: go2                 # the simulated Go2 under the learned low-level controller
controller: default       # the shipped siglona/assets/go2_controller.pt, or a path (a trained RUN_DIR/controller.pt, or where `python -m siglona.envs.controller promote` put it)
controller_format: checkpoint # torchscript: TorchScript modules too (they run the file's code while loading: trusted files only)
controller_obs_size: null # input width of a TorchScript controller
min_gravity_z: -0.5
reset_forward: false      # MuJoCo's forward pass after a reset: not needed (the reset observation reads only qpos / qvel; the next step recomputes the rest; same rollout); true for terms that read xpos, contacts or sensors of a reset world
objects:
  mix: paper              # paper: cuboid, sphere, cylinder, the 26 scanned items, box, basket (containers); paper_half: 13 of the scans (scanned_train); procedural: no scans; none
  names: []               # added to the mix: registry names, mesh files, folders, {path: f.obj, scale: 0.001, container: true|false|auto, name: label}
  variants: 32            # random draws of each procedural shape
  num_points: 1000        # surface points per object
  objects_dir: null       # folder of the scanned items; null: $SIGLONA_OBJECTS, ../shared/objects of a checkout, else ~/.cache/siglona/objects (fetched on first use)
  vertical_prob: 0.01     # a cuboid / cylinder stands on end (else lies; scans and meshes keep their file's +z up)
  random_up_axis: false   # true: graspables rest on a random face instead
  seed: 0
spawn:
  ahead: [1.0, 3.0]
  aside: [-1.0, 1.0]
  release_prob: 0.4
  near_xy_noise: 0.1
  near_yaw_noise: 0.3
geometry:
  aperture: 0.12
  offset_short: 0.05
  offset_long: 0.07
  offset_release: 0.10
  release_height: 0.05
  hint_distance: 0.4
  nominal_base_height: 0.28
  gripper_center: [0.41, 0.0, -0.07]
  pitch_limit: 0.5235987755982988
  w_pos: [2.0, 1.0, 0.1]
  w_rot: [0.0, 0.5, 1.0]
  success_bounds: [0.05, 0.03, 0.10, 0.15]
  failure_bounds: [0.10, 0.10, 0.20, 0.20]
reward:
  sigma: 0.04
  k: 1.0
  use_hint: true
  dt_scale: true   # each step's reward is weight x term x 0.02 s (legged_gym's convention, as task=locomotion)
  weights:
    r_hint: 0.4
    r_opt: 20.0
    r_miss: -0.1
    r_roll: -2.0
    r_ang: -0.1
    r_smooth: -0.01
    r_limit: -0.1
asc:
  enabled: true
  s_thresh: 0.15
  lam: 5.0
  near_start: 0.8
  near_end: 0.1
  fail_start: 0.2
  fail_end: 0.5
  success_ema: 0.01
  replay_size: 8192
camera_randomization:
  enabled: true
  pos: [0.02, 0.005, 0.02]
  rot_deg: [0.5, 2.0, 0.5]
obs_noise:
  enabled: true
  lin_vel: 0.1
  ang_vel: 0.1
  gravity: 0.1
randomization:
  enabled: true
  friction: [0.2, 5.0]
  restitution: [0.0, 0.9]
  added_mass: [-1.0, 2.0]
  com_shift: [-0.03, 0.03]
