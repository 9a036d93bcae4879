# The MRCLAM experiment with the commands as given (issue 13's stage-4 defaults, before stage 6's fleet
# calibration of the commanded odometry; docs/results.md, "The commanded odometry's scale and bias").
# Dataset6 halves (ekf_range_bearing): first 0.20658 m, second 0.17148 m.
# ssavlad mrclam DATASET_DIR --config configs/mrclam_odometry_uncalibrated.yaml --out OUT.json
odometry: {v_scale: 1.0, omega_scale: 1.0, omega_bias: 0.0}
