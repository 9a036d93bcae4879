# The README's main job: the whole pipeline on the embedded synthetic world, in a few minutes on 2 cores.
#   ssavlad eval --config configs/quick.yaml --out runs/quick
# Rendered images -> SIFT -> codebook -> VLAD / RNN-VLAD / SSA-VLAD -> retrieval (vision fix)
# + WSN centroid (Eq. 7) -> batched EKF-SLAM (Eqs. 8-20) -> Table 1, Figs 1-4, CDFs, sigma curves.
name: quick
datasets:
  - {name: world_small, kind: world, config: world_small.yaml}
methods: [VLAD, RNN-VLAD, SSA-VLAD]
ks: [16, 32, 64]              # the "dimension length" axis: K x 128
sigma_scales: [0.25, 0.5, 1.0]      # SSA-VLAD sigma, in units of the median nearest-center distance
seeds: [0, 1, 2]              # codebook and perturbation seeds
codebook: {train_on: [train]}
retrieval: {k: 5, temperature: 0.02, sigma0: 0.25}
report: {table_sigma: 0.25}
