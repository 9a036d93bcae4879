# Defaults of `ssavlad mrclam` / `python -m eval.mrclam`, tuned on MRCLAM Dataset6 only and used
# unchanged on every other MRCLAM dataset. Same values as the dataclass defaults in
# ssavlad_torch/evaluation/mrclam.py; every key is optional.
grid:
  dt: 0.05              # s per filter step
  max_hold: 1.0         # s an odometry command is held across a gap
motion:                 # Eq. 19: variance per metre travelled / per radian turned
  k_x: 3.0e-4
  k_y: 3.0e-4
  k_s_theta: 3.0e-2
  k_theta_theta: 1.0e-2
  input_var: 0.0
  input_var_per_m: 0.0
  wheel_base: null      # null: the dataset's (iRobot Create, 0.26 m)
init:                   # initial pose from ground truth, with this uncertainty
  sigma_xy: 0.05
  sigma_theta: 0.05
range_bearing:          # camera sightings of the landmarks
  sigma_range: 0.1      # m, plus sigma_range_per_m per metre of range
  sigma_range_per_m: 0.08
  sigma_bearing: 0.01   # rad
  gate: 0.99999         # chi-square gate probability
  max_range: null
centroid:               # landmarks as anchor nodes, "received" = "sighted" (Eq. 7)
  window: 5.0           # s
  threshold: 1          # sightings in the window to be connected
  min_anchors: 1
  weighting: none       # none | count | rssi
  rate_hz: 1.0          # fixes fed to the EKF per second
  sigma: 6.0            # m, fix std in the EKF (biased, time-correlated errors)
  gate: null
  gated_max_range: 3.0  # m, range gate of the *_range_gated variants (radio-like)
reacquire:              # heading loss: inflate the pose covariance after repeated gate rejections
  enabled: true
  after: 5
  var_xy: 0.25
  var_theta: 0.25
