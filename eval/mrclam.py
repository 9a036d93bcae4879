"""Entry point ``python -m eval.mrclam``: the MRCLAM real-data experiment, same as ``ssavlad mrclam``
(see ``--help``).

    python -m eval.mrclam ../shared/data/mrclam/Dataset6 --out mrclam.json
"""

import sys

from ssavlad_torch.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["mrclam", *sys.argv[1:]]))
