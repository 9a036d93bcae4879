"""Entry point ``python -m training.train_codebook``: train a codebook from an image folder: same as
``ssavlad train-codebook`` (see ``--help``)."""

import sys

from ssavlad_torch.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["train-codebook", *sys.argv[1:]]))
