# The Pioneer 2: a wheeled differential-drive base with a fixed wide webcam (thesis 2.1).
# Every field is documented in docs/bodies.md.
name: pioneer
description: Pioneer 2-DX, differential drive, fixed wide camera at 0.7 m (the thesis's source robot)
locomotion:
  model: differential
  mass: 9.0             # kg (Pioneer 2-DX)
  radius: 0.22          # m, footprint as a circle
  wheel_base: 0.33      # m
  max_v: 0.75           # m/s
  max_w: 2.0            # rad/s
  max_accel: 1.0        # m/s^2
  max_ang_accel: 4.0    # rad/s^2
api:
  - {name: v, min: -0.75, max: 0.75, unit: m/s}
  - {name: w, min: -2.0, max: 2.0, unit: rad/s}
camera:
  mount:
    height: 0.7         # m above the floor
    forward: 0.1        # m ahead of the wheel axle
    tilt_deg: 22.0      # looking down, so the ball on the floor stays in view
  # a wide webcam: strong barrel distortion, slightly warm colours
  width: 320
  height: 240
  hfov_deg: 70.0
  vfov_deg: null        # square pixels
  k1: -0.18
  k2: 0.02
  colour_matrix: [[0.95, 0.03, 0.0], [0.02, 0.97, 0.03], [0.0, 0.05, 1.05]]
  colour_offset: [-4.0, 2.0, 8.0]
  noise_std: 6.0
  brightness_jitter: 4.0
  noise_bank: 16
head: null
detector:               # HSV boxes (OpenCV: H 0-179), tuned on this camera's colour response
  min_area_px: 6
  target: [[[0, 120, 80], [9, 255, 255]], [[168, 120, 80], [179, 255, 255]]]
  obstacle: [[[45, 110, 60], [80, 255, 255]]]
