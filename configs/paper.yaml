# The full sweep of the paper's section 3: the larger synthetic world, the dimension axis from 2048 to
# 32768 (K = 16..256) plus PCA dimensions, a sigma sweep, 5 seeds, robustness scenarios; plus the real
# Corridor retrieval and the MRCLAM filter runs. Takes a while on 2 cores (SIFT of ~1700 frames, 25
# codebooks, ...); interrupted runs resume.
#   ssavlad eval --config configs/paper.yaml --out runs/paper
name: paper
datasets:
  - {name: world_paper, kind: world, config: world_paper.yaml}
  - {name: corridor, kind: corridor, path: ../../shared/data/corridor, train_on: [db]}
  - {name: Dataset6, kind: mrclam, path: ../../shared/data/mrclam/Dataset6}
methods: [VLAD, RNN-VLAD, SSA-VLAD]
ks: [16, 32, 64, 128, 256]
pca_dims: [64, 128]
sigma_scales: [0.1, 0.25, 0.5, 1.0]
seeds: [0, 1, 2, 3, 4]
codebook: {train_on: [train]}
report: {table_sigma: 0.25, table_k: 128}
