"""``python -m wynda``: the same entry point as the ``wynda`` script."""

from wynda.cli import main

raise SystemExit(main())
