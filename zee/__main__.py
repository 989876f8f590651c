"""The ``zee`` command (and ``python -m zee``): :func:`zee.cli.main`, with Ctrl-C honoured from the first moment.

Importing :mod:`zee.cli` takes a while (Zenoh, msgspec, rich, ...; a second or more on a busy host). A Ctrl-C
meanwhile exits 130, as one during a command does, instead of printing the traceback of an import.
"""

from __future__ import annotations

import sys

EXIT_INTERRUPTED = 130  # zee.exitcodes.EXIT_INTERRUPTED, not imported: that import may be what is interrupted


def main() -> int:
    try:
        from zee.cli import main as cli

        return cli()
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
