# A small synthetic building floor (20 m x 15 m): a corridor with four rooms to the south and three
# to the north. About 600 frames: db ~130, two query traversals and one calibration traversal ~130
# each, 60 train views.
# Generate:  ssavlad make-world --config configs/world_small.yaml --out runs/world_small
# Units: metres, radians, seconds. Every key is optional (defaults in ssavlad_torch/sim/*.py).
name: world_small
seed: 0

floorplan:
  size: [20.0, 15.0]          # outer walls: [0, 20] x [0, 15]
  wall_height: 2.5
  walls:                      # interior walls; doors = [centre along the wall from its start, width]
    - {start: [0, 6], end: [20, 6], doors: [[2.5, 1.2], [7.5, 1.2], [12.5, 1.2], [17.5, 1.2]]}
    - {start: [0, 9], end: [20, 9], doors: [[3.5, 1.2], [10.0, 1.2], [16.5, 1.2]]}
    - {start: [5, 0], end: [5, 6]}
    - {start: [10, 0], end: [10, 6]}
    - {start: [15, 0], end: [15, 6]}
    - {start: [7, 9], end: [7, 15]}
    - {start: [13, 9], end: [13, 15]}

textures:
  panel_width: 2.5            # each wall face is cut into ~2.5 m panels, one texture each
  texels_per_m: 100

posters:
  count: 8                    # the landmarks: framed pictures on the walls

camera:
  width: 320
  height: 240
  hfov_deg: 60.0
  height_m: 1.2

robot:
  wheel_base: 0.26
  radius: 0.18
  speed: 0.5
  odometry_rate_hz: 20.0
  camera_rate_hz: 1.0
  odometry_noise: {k_s: 5.0e-4, k_s_theta: 2.0e-4, k_theta_theta: 1.0e-3}   # ~1 m dead-reckoning drift

# The database route: east along the corridor, a loop in the middle north room, a loop in the
# south-east room, then back west along the corridor.
route:
  - [1.5, 7.5]
  - [10.0, 7.5]
  - [10.0, 11.5]
  - [12.0, 13.0]
  - [8.0, 13.0]
  - [10.0, 11.5]
  - [10.0, 7.5]
  - [17.5, 7.5]
  - [17.5, 3.0]
  - [18.5, 1.5]
  - [16.5, 1.5]
  - [17.5, 3.0]
  - [17.5, 7.5]
  - [1.5, 7.5]

queries:                      # query0, query1: the route again under changed conditions
  - {gain: 0.7, gamma: 1.2, noise_std: 0.025, blur_sigma: 1.0, lateral_offset: 0.25, speed_scale: 0.9}
  - {gain: 1.3, gamma: 0.8, noise_std: 0.03, blur_sigma: 1.5, lateral_offset: -0.2, speed_scale: 1.1}

calibration:                  # cal0: a held-out run with ground truth; the sweep calibrates the fixes' noise on it
  - {gain: 0.85, gamma: 1.1, noise_std: 0.03, blur_sigma: 1.4, lateral_offset: 0.22, speed_scale: 1.0}

train:
  count: 60                   # random views for codebook training

sightings: {max_range: 4.0, range_std: 0.15, bearing_std: 0.03, rel_theta_std: 0.05}

wsn:
  layout: grid
  spacing: 4.0                # 5 x 4 anchors
  beacon_rate_hz: 2.0
  wall_loss_db: 3.0
  path_loss: {p0_dbm: -45.0, exponent: 3.0, shadowing_db: 4.0, sensitivity_dbm: -66.0, packet_loss: 0.05}
