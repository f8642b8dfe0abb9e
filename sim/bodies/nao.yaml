# The Nao: a walking humanoid with its top camera on a two-joint head (thesis 1.2, 2.1, 4.3, 5.5).
# Where the numbers come from: sim/nao.py's docstring. Every field: docs/bodies.md.
name: nao
description: Aldebaran Nao V4, legged gait, narrow camera on a moving head (the thesis's target robot)
locomotion:
  model: legged
  radius: 0.13                # m: footprint as a circle (shoulders 0.275 m wide)
  step_hz: 2.0                # steps per second
  max_forward: 0.1            # m/s at forward = 1
  max_backward: 0.05          # m/s at forward = -1
  max_strafe: 0.05            # m/s at strafe = +-1
  max_turn: 0.5               # rad/s at turn = +-1
  max_step_change: 0.5        # a step differs from the last by at most this fraction of a full step
  start_lag_s: 0.2            # weight shift before the first step
  deadband: 0.05              # |command| below this is zero
  velocity_modulation: 0.8    # body speed over a step: mean x (1 - m cos 2 pi phase)
  drift: true                 # veers right while walking forward (thesis 5.5)
  drift_turn_per_m: -0.12     # rad per metre walked forward; negative = to the right
  drift_strafe_per_m: -0.02   # m sideways per metre walked forward
  step_length_noise: 0.05     # relative sd of each step's length
  step_heading_noise: 0.004   # rad sd of each step's heading, at a full step
  sway_m: 0.02                # gait jolts of the torso, and so of the camera
  roll_deg: 2.5
  bob_m: 0.005
  pitch_deg: 1.0
  yaw_deg: 1.0
  heel_strike_deg: 1.5
api:                          # NAOqi's ALMotion.moveToward, normalised
  - {name: forward, min: -1.0, max: 1.0, unit: "1"}
  - {name: strafe, min: -1.0, max: 1.0, unit: "1"}
  - {name: turn, min: -1.0, max: 1.0, unit: "1"}
camera:
  mount:
    torso_height: 0.31        # m
    neck_offset: 0.1265       # m, head joint above the torso
    forward: 0.05871          # m, lens ahead of the head joint
    up: 0.06364               # m, lens above the head joint
    tilt_deg: 1.2
  # the NAO V4 top camera: narrow, little distortion, cool and washed-out colours, noisier
  width: 320
  height: 240
  hfov_deg: 60.9
  vfov_deg: 47.6
  k1: -0.04
  k2: 0.0
  colour_matrix: [[0.867, 0.217, 0.217], [0.158, 0.633, 0.158], [0.15, 0.15, 0.6]]
  colour_offset: [12.0, 0.0, -4.0]
  noise_std: 8.0
  brightness_jitter: 5.0
  noise_bank: 16
head:
  yaw_limits_deg: [-119.5, 119.5]
  pitch_limits_deg: [-38.5, 29.5]
  shell_limits: true          # the pitch range shrinks with the yaw (Aldebaran's anti-collision table)
  noload_deg_s: [473.7, 412.2]
  speed_fraction: 0.2         # of the no-load speed, as a tracking loop sends it
detector:                     # the red notebook comes out magenta, the green ball cyan-green
  min_area_px: 6
  target: [[[152, 85, 50], [179, 255, 255]]]
  obstacle: [[[66, 90, 50], [90, 255, 255]]]
