"""``python -m eval``: the ``ovmap-eval`` command."""

from eval.cli import main

raise SystemExit(main())
