# Real indoor images (Corridor, Milford 2013, via VPR-Bench): retrieval recall@1/@5 and the frame error
# of the top match, per method x K x sigma x seed. No poses, so no filter rows.
#   ssavlad eval --config configs/corridor.yaml --out runs/corridor
# The visual vocabulary is unsupervised (no labels), trained on the descriptors of both traversals.
name: corridor
datasets:
  - {name: corridor, kind: corridor, path: ../../shared/data/corridor}
methods: [VLAD, RNN-VLAD, SSA-VLAD]
ks: [16, 32, 64, 128]
sigma_scales: [0.1, 0.15, 0.25, 0.5, 1.0]
seeds: [0, 1, 2]
sift: {}                      # OpenCV SIFT defaults, native 160x120 images
codebook: {train_on: [db, query]}
report: {table_sigma: 0.25}
