"""``python -m ssavlad_torch.cli``: the same as the ``ssavlad`` command."""

from . import main

if __name__ == "__main__":
    raise SystemExit(main())
