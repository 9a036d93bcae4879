"""Entry points that train what the encoders need: ``python -m training.train_codebook`` (SIFT of an
image folder, then k-means) and ``python -m training.fit_pca`` (an encoder's PCA)."""
