# Issue 13, robust-update candidate 3: the iterated EKF (Gauss-Newton on each range-bearing
# sighting, 3 iterations), gate 0.999 (docs/results.md, "The measurement update: Huber and the iterated EKF").
range_bearing: {update: iekf, update_iterations: 3, gate: 0.999}
