# The TUNING WORLDS: the quick sweep's world (configs/world_small.yaml) generated with six seeds (six
# floor textures, poster placements, anchor shadowing and odometry noise draws), at K = 64 only. These
# worlds chose the filter and retrieval settings (docs/results.md), so they are not evidence for the
# fusion claims: configs/fusion_fresh.yaml (seeds 100-105) is. table1.md ends with a table of fused /
# vision-only / WSN-only errors per world and counts the (world, method) pairs where the fused filter
# is below both. About 2 minutes on 2 cores.
#   ssavlad eval --config configs/fusion_worlds.yaml --out runs/fusion_worlds
name: fusion_worlds
datasets:
  - {name: world_small, kind: world, config: world_small.yaml}
  - {name: world_small_s1, kind: world, config: world_small.yaml, seed: 1}
  - {name: world_small_s2, kind: world, config: world_small.yaml, seed: 2}
  - {name: world_small_s3, kind: world, config: world_small.yaml, seed: 3}
  - {name: world_small_s4, kind: world, config: world_small.yaml, seed: 4}
  - {name: world_small_s5, kind: world, config: world_small.yaml, seed: 5}
methods: [VLAD, RNN-VLAD, SSA-VLAD]
ks: [64]
sigma_scales: [0.25]
seeds: [0, 1, 2]
codebook: {train_on: [train]}
retrieval: {k: 5, temperature: 0.02, sigma0: 0.25}
robustness: {enabled: false}
report: {table_sigma: 0.25}
