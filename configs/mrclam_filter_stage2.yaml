# The MRCLAM filter's defaults of issue 13's stage 2, before stage 4's RMSE-objective fit on the first
# half of Dataset6 (docs/results.md, "The velocity motion model and the FilterPy reference"): the
# FilterPy reference's velocity-model alphas 10 x (0.2, 0.005, 0.5, 0.2) on the 0.05 s grid, range
# 1.2 m, bearing 0.01 rad, gate 0.999, no re-acquisition. Dataset6 RMSE 0.197 m (first half 0.2129,
# second half 0.1720 m).
# ssavlad mrclam DATASET_DIR --config configs/mrclam_filter_stage2.yaml --out OUT.json
motion: {k_x: 0.0, k_y: 0.0, k_s_theta: 0.0, k_theta_theta: 0.0,
         alpha1: 2.0, alpha2: 0.05, alpha3: 5.0, alpha4: 2.0}
range_bearing: {sigma_range: 1.2, sigma_range_per_m: 0.0, sigma_bearing: 0.01, gate: 0.999}
reacquire: {enabled: false}
