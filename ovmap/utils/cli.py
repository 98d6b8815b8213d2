"""What ovmap's command-line tools share."""

from __future__ import annotations

import sys


def fail(prog: str, message: str) -> int:
    """Prints ``<prog>: error: <message>`` to stderr (argparse's form) and returns exit code 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2
