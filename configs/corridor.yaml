# Real indoor images (Corridor, Milford 2013, via VPR-Bench): retrieval recall@1/@5 and the frame error
# of the top match, per method x K x sigma x seed. No poses, so no filter rows.
#   ssavlad eval --config configs/corridor.yaml --out runs/corridor
# Map-only protocol: the visual vocabulary (and any PCA) is trained on the reference (db) images only,
# never on the queries. The transductive variant (codebook on db + query, which no user can do) is an
# explicit option, not the headline:
#   ssavlad eval --config configs/corridor.yaml --out runs/corridor_trans \
#       --set 'codebook.train_on=[db, query]' --set codebook.transductive=true
# Features: dense multi-scale RootSIFT (patch sizes 8/12/16 px, step half the size), the setting of the
# issue that asked for it, fixed before any query was looked at (docs/results.md, "Corridor"). OpenCV's
# descriptor computed by the batched torch backend (features/dense_conv.py: 8.6x OpenCV's grid compute,
# R@1 within 0.02 of it; docs/benchmarks.md); dense_backend: opencv gives cv2.SIFT.compute itself.
name: corridor
datasets:
  - {name: corridor, kind: corridor, path: ../../shared/data/corridor}
methods: [VLAD, RNN-VLAD, SSA-VLAD]
ks: [16, 32, 64, 128]
sigma_scales: [0.1, 0.15, 0.25, 0.5, 1.0]
seeds: [0, 1, 2]
sift: {detector: dense, dense_sizes: [8, 12, 16], dense_step: 0.5, root_sift: true, dense_backend: torch}
# SSA-VLAD's sigma: the map-split rule (evaluation/map_split.py: pseudo-queries from the map traversal
# alone, gaps 4/6/8 frames, ties to the default 0.25) picks one of sigma_scales per K and seed; its rows
# are scenario retrieval-sigma-map (the headline). Every sigma's rows are kept (scenario retrieval).
encoder: {intra: true, sigma_rule: map-split}
codebook: {train_on: [db], backend: faiss}
# top-10 re-ranked by dense spatial scoring (ssavlad_torch/rerank_dense.py: the dense RootSIFT grids
# compared cell by cell within a 16 px shift, re-sorted by that score alone; radius and re-sort fixed
# a priori, and the model made the default by the rule written before its run: docs/results.md,
# "Dense spatial re-ranking"). The earlier model, MAGSAC fundamental-matrix inliers fused with the
# retrieval score by a weight fitted on the map split, is
#   --set retrieval.rerank_model=fundamental --set retrieval.rerank_fusion=map-split
# SeqSLAM L = 10 (its published default)
retrieval: {rerank_k: 10, rerank_model: dense-grid, rerank_radius: 16.0, seq_length: 10}
report: {table_sigma: 0.25}
