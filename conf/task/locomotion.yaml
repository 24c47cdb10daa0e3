# @package _global_
# Command tracking: trains the low-level controller that the SigLoMa task drives.
# (A global package, so that it can select the controller's policy and PPO settings.)
defaults:
  - override /policy: locomotion
  - override /algo: ppo_locomotion

task:
  name: locomotion
  episode_s: 20.0
  action_scale: 0.25
  tracking_sigma: 0.25
  pitch_sigma: 0.05
  air_time_target: 0.5
  soft_joint_limit: 0.9
  push_interval_s: 8.0
  push_vel: 0.5
  min_gravity_z: -0.5
  commands:
    v_x: [-0.5, 1.0]
    v_y: [-0.5, 0.5]
    w_z: [-1.0, 1.0]
    pitch: [-0.57, 0.57]
    zero_prob: 0.1
    interval_s: [4.0, 8.0]
  rewards:
    tracking_lin_vel: 1.5
    tracking_ang_vel: 0.75
    tracking_pitch: 1.0
    lin_vel_z: -2.0
    ang_vel_xy: -0.05
    roll: -5.0
    torques: -2.0e-4
    joint_acc: -2.5e-7
    action_rate: -0.01
    feet_air_time: 1.0
    collisions: -1.0
    joint_limits: -10.0
    stand_still: -0.5
    termination: 0.0
  randomization:
    enabled: true
    friction: [0.3, 2.0]
    restitution: [0.0, 0.5]
    added_mass: [-1.0, 2.0]
    com_shift: [-0.03, 0.03]
  init:
    joint_scale: [0.8, 1.2]
    xy_range: 0.0
    random_yaw: true
    lin_vel: 0.2
    ang_vel: 0.2
  proprio:
    ang_vel_scale: 0.25
    joint_vel_scale: 0.05
    command_scale: [2.0, 2.0, 0.25, 1.0]
    noise: true
    noise_ang_vel: 0.2
    noise_gravity: 0.05
    noise_joint_pos: 0.01
    noise_joint_vel: 1.5
    history: 5
