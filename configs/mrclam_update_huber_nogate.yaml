# Issue 13, robust-update candidate 2: Huber (IRLS, 3 iterations, k = 1.345) instead of the
# chi-square gate (docs/results.md, "The measurement update: Huber and the iterated EKF").
range_bearing: {update: huber, huber_k: 1.345, update_iterations: 3, gate: null}
