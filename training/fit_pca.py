"""Entry point ``python -m training.fit_pca``: fit an encoder's PCA on training images: same as
``ssavlad fit-pca`` (see ``--help``)."""

import sys

from ssavlad_torch.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["fit-pca", *sys.argv[1:]]))
