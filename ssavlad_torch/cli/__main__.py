"""``python -m ssavlad_torch.cli``: the same as the ``ssavlad`` command."""

from . import main

raise SystemExit(main())
