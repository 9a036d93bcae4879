# Issue 13, the robust-update candidates (docs/results.md, "The measurement update: Huber and the
# iterated EKF"): candidate 1, Huber M-estimation of each range-bearing innovation (IRLS, 3
# iterations, threshold 1.345 innovation stds) beside the chi-square gate 0.999; noise: the defaults.
# python -m eval.mrclam_holdout DATASET_DIR --time-fraction 0,0.5 configs/mrclam_update_huber.yaml
range_bearing: {update: huber, huber_k: 1.345, update_iterations: 3, gate: 0.999}
