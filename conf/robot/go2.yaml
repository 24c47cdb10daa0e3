# Unitree Go2 from mujoco_menagerie (go2_mjx) + gripper + ego camera (FACTS.md).
entry: go2_mjx
timestep: 0.005
kp: 30.0
kd: 0.75
default_joint_pos: [0.1, 0.8, -1.5, -0.1, 0.8, -1.5, 0.1, 1.0, -1.5, -0.1, 1.0, -1.5]
start_height: 0.42
gripper: true
gripper_center: [0.41, 0.0, -0.07]
gripper_aperture: 0.12
gripper_mass: 0.3
visual: false
floor_friction: 1.0
camera:
  pos: [0.305, 0.017, 0.128]
  pitch_deg: 33.0
  width: 320
  height: 180
  fx: 227.38
  fy: 227.25
  cx: 162.88
  cy: 92.34
