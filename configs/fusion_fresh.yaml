# Fusion on FRESH worlds: the quick sweep's world (configs/world_small.yaml) generated with six seeds
# (100-105) that never informed any setting. The seeds were fixed (2026-12-18, before any run of them)
# as "the six seeds after 99", far from the tuning worlds 0-5 of configs/fusion_worlds.yaml, which
# chose the filter and retrieval settings. Everything else is configs/fusion_worlds.yaml's.
#   ssavlad eval --config configs/fusion_fresh.yaml --out runs/fusion_fresh
name: fusion_fresh
datasets:
  - {name: world_small_s100, kind: world, config: world_small.yaml, seed: 100}
  - {name: world_small_s101, kind: world, config: world_small.yaml, seed: 101}
  - {name: world_small_s102, kind: world, config: world_small.yaml, seed: 102}
  - {name: world_small_s103, kind: world, config: world_small.yaml, seed: 103}
  - {name: world_small_s104, kind: world, config: world_small.yaml, seed: 104}
  - {name: world_small_s105, kind: world, config: world_small.yaml, seed: 105}
methods: [VLAD, RNN-VLAD, SSA-VLAD]
ks: [64]
sigma_scales: [0.25]
seeds: [0, 1, 2]
codebook: {train_on: [train]}
retrieval: {k: 5, temperature: 0.02, sigma0: 0.25}
robustness: {enabled: false}
report: {table_sigma: 0.25}
# RNN-VLAD's readings (issue 13): r = 1..4 nearest centers, weights decay**rank; decay 1 is the
# hard-assignment reading (equal weights). The default reading (r 3, decay 0.5) is the RNN-VLAD rows.
encoder:
  rnn_readings:
    - {r: 1, decay: 1.0}
    - {r: 2, decay: 0.25}
    - {r: 2, decay: 0.5}
    - {r: 2, decay: 1.0}
    - {r: 3, decay: 0.25}
    - {r: 3, decay: 1.0}
    - {r: 4, decay: 0.25}
    - {r: 4, decay: 0.5}
    - {r: 4, decay: 1.0}
