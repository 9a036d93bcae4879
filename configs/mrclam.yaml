# Real robot data (UTIAS MRCLAM Dataset6): odometry, camera range-bearing sightings of 15 landmarks,
# Vicon ground truth, 5 robots. The WSN centroid comes from the sightings (landmarks stand in as anchor
# nodes, "received" = "sighted"). There are no images, so the vision rows are N/A.
# Filter defaults: the MrclamConfig dataclass (ssavlad mrclam --print-config), tuned on Dataset6 only,
# unchanged for Datasets 1-9.
#   ssavlad eval --config configs/mrclam.yaml --out runs/mrclam
name: mrclam
datasets:
  - {name: Dataset6, kind: mrclam, path: ../../shared/data/mrclam/Dataset6}
seeds: [0]
