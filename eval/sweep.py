"""Entry point ``python -m eval.sweep``: the evaluation sweep, same as ``ssavlad eval``
(``python -m eval.sweep --config C --out DIR``)."""

import sys

from ssavlad_torch.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["eval", *sys.argv[1:]]))
