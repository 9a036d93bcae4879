# Issue 13, robust-update candidate 4: iterated EKF with Huber weights (3 iterations, k = 1.345),
# gate 0.999 (docs/results.md, "The measurement update: Huber and the iterated EKF").
range_bearing: {update: iekf-huber, huber_k: 1.345, update_iterations: 3, gate: 0.999}
