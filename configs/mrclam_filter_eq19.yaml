# The MRCLAM filter's hand-set defaults before issue 13's velocity-model defaults (Eq. 19 motion
# noise, range noise 0.1 + 0.08 r m, gate 0.99999, re-acquisition on): Dataset6 RMSE 0.207 m.
# ssavlad mrclam DATASET_DIR --config configs/mrclam_filter_eq19.yaml --out OUT.json
motion: {k_x: 3.0e-4, k_y: 3.0e-4, k_s_theta: 3.0e-2, k_theta_theta: 1.0e-2,
         alpha1: 0.0, alpha2: 0.0, alpha3: 0.0, alpha4: 0.0}
range_bearing: {sigma_range: 0.1, sigma_range_per_m: 0.08, sigma_bearing: 0.01, gate: 0.99999}
reacquire: {enabled: true}
