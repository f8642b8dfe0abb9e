# A holonomic base (the third body, declared only by this file): omni wheels that drive forward,
# sideways and around at once, no head, and a low wide camera tilted up with a green-tinted
# response. Different in kind from both the Pioneer (it strafes) and the Nao (it rolls, no gait,
# no head). Every field: docs/bodies.md.
name: omni
description: holonomic base on omni wheels, low wide camera tilted up, no head
locomotion:
  model: holonomic
  mass: 6.0             # kg
  radius: 0.18          # m, footprint as a circle
  max_forward: 0.4      # m/s at forward = +-1
  max_strafe: 0.3       # m/s at strafe = +-1
  max_turn: 1.5         # rad/s at turn = +-1
  max_accel: 0.8        # m/s^2 on each axis
  max_ang_accel: 3.0    # rad/s^2
api:
  - {name: forward, min: -1.0, max: 1.0, unit: "1"}
  - {name: strafe, min: -1.0, max: 1.0, unit: "1"}
  - {name: turn, min: -1.0, max: 1.0, unit: "1"}
camera:
  mount:
    height: 0.25        # m: low, under a table's edge
    forward: 0.12
    tilt_deg: -8.0      # negative: tilted up
  width: 320
  height: 240
  hfov_deg: 90.0
  vfov_deg: null
  k1: -0.10
  k2: 0.01
  colour_matrix: [[0.92, 0.10, 0.02], [0.06, 1.02, 0.08], [0.04, 0.14, 0.82]]
  colour_offset: [6.0, 4.0, -6.0]
  noise_std: 7.0
  brightness_jitter: 4.0
  noise_bank: 16
head: null
detector:               # through this response the notebook stays red (H 0-2, S ~175) and the
  min_area_px: 6        # floor turns green-grey (H 61-68 but S < 50), so the ball's box needs S >= 110
  target: [[[0, 120, 60], [10, 255, 255]], [[170, 120, 60], [179, 255, 255]]]
  obstacle: [[[50, 110, 50], [76, 255, 255]]]
