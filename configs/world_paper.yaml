# The larger world for the paper-style sweep: a 30 m x 20 m floor with two corridors, four rooms to
# the south and five to the north; a ~145 m database route through the corridors and four rooms,
# four query traversals under changed conditions, two calibration traversals, 300 training views.
# Generate:  ssavlad make-world --config configs/world_paper.yaml --out runs/world_paper
name: world_paper
seed: 0

floorplan:
  size: [30.0, 20.0]
  wall_height: 2.5
  walls:
    # corridor A (y 8..11) across the floor; corridor B (x 14..17) runs south from it
    - {start: [0, 8], end: [30, 8], doors: [[3.5, 1.2], [10.5, 1.2], [15.5, 3.0], [20.0, 1.2], [27.0, 1.2]]}
    - {start: [0, 11], end: [30, 11], doors: [[3.0, 1.2], [9.0, 1.2], [15.0, 1.2], [21.0, 1.2], [27.0, 1.2]]}
    - {start: [14, 0], end: [14, 8], doors: [[4.0, 1.2]]}
    - {start: [17, 0], end: [17, 8], doors: [[4.0, 1.2]]}
    - {start: [7, 0], end: [7, 8]}
    - {start: [23.5, 0], end: [23.5, 8]}
    - {start: [6, 11], end: [6, 20]}
    - {start: [12, 11], end: [12, 20]}
    - {start: [18, 11], end: [18, 20]}
    - {start: [24, 11], end: [24, 20]}

textures:
  panel_width: 2.5
  texels_per_m: 100

posters:
  count: 30

camera: {width: 320, height: 240, hfov_deg: 60.0, height_m: 1.2}

robot:
  wheel_base: 0.26
  radius: 0.18
  speed: 0.5
  odometry_rate_hz: 20.0
  camera_rate_hz: 1.0
  odometry_noise: {k_s: 5.0e-4, k_s_theta: 2.0e-4, k_theta_theta: 1.0e-3}

route:
  - [1.5, 9.5]
  - [9.0, 9.5]
  - [9.0, 15.5]     # north room 2
  - [10.5, 18.0]
  - [7.5, 18.0]
  - [9.0, 15.5]
  - [9.0, 9.5]
  - [15.5, 9.5]
  - [15.5, 4.0]     # down corridor B
  - [19.5, 4.0]     # south-east room 1
  - [21.5, 6.0]
  - [21.5, 2.0]
  - [19.5, 4.0]
  - [15.5, 4.0]
  - [15.5, 9.5]
  - [27.0, 9.5]
  - [27.0, 15.5]    # north room 5
  - [28.5, 18.0]
  - [25.5, 18.0]
  - [27.0, 15.5]
  - [27.0, 9.5]
  - [3.0, 9.5]
  - [3.0, 15.0]     # north room 1

queries:
  - {gain: 0.75, gamma: 1.15, noise_std: 0.015, blur_sigma: 0.8, lateral_offset: 0.25, speed_scale: 0.9}
  - {gain: 1.25, gamma: 0.85, noise_std: 0.025, blur_sigma: 1.2, lateral_offset: -0.2, speed_scale: 1.1}
  - {gain: 0.6, gamma: 1.3, noise_std: 0.03, blur_sigma: 0.5, lateral_offset: 0.1, speed_scale: 1.0}
  - {gain: 1.1, gamma: 1.0, noise_std: 0.02, blur_sigma: 1.5, lateral_offset: -0.3, speed_scale: 0.8}

calibration:                  # held-out runs with ground truth: the sweep calibrates the fixes' noise on them
  - {gain: 0.85, gamma: 1.1, noise_std: 0.03, blur_sigma: 1.4, lateral_offset: 0.22, speed_scale: 1.0}
  - {gain: 1.2, gamma: 0.9, noise_std: 0.02, blur_sigma: 1.0, lateral_offset: -0.15, speed_scale: 1.0}

train:
  count: 300

sightings: {max_range: 4.0, range_std: 0.15, bearing_std: 0.03, rel_theta_std: 0.05}

wsn:
  layout: grid
  spacing: 4.0                # 8 x 5 anchors
  beacon_rate_hz: 2.0
  wall_loss_db: 3.0
  path_loss: {p0_dbm: -45.0, exponent: 3.0, shadowing_db: 4.0, sensitivity_dbm: -66.0, packet_loss: 0.05}
