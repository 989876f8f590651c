"""The ``zee`` command (and ``python -m zee``): :func:`zee.cli.main`, with Ctrl-C honoured from the first moment.

Importing :mod:`zee.cli` takes a while (Zenoh, msgspec, rich, ...; a second or more on a busy host). A Ctrl-C
meanwhile exits 130, as one during a command does, instead of printing the traceback of an import.
"""

from __future__ import annotations

import sys
from typing import Any

EXIT_INTERRUPTED = 130  # zee.exitcodes.EXIT_INTERRUPTED, not imported: that import may be what is interrupted


def main() -> int:
    # A Ctrl-C that lands in a callback the interpreter runs for the import machinery (the weakref callback
    # dropping a module lock) cannot propagate: Python would print "Exception ignored in ... KeyboardInterrupt"
    # and go on importing. It is noted instead, and honoured once the import is done.
    interrupted = False

    def note_interrupt(unraisable: Any) -> None:
        nonlocal interrupted
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            interrupted = True
        else:
            sys.__unraisablehook__(unraisable)

    sys.unraisablehook = note_interrupt
    try:
        from zee.cli import main as cli
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    finally:
        sys.unraisablehook = sys.__unraisablehook__
    if interrupted:
        return EXIT_INTERRUPTED
    try:
        return cli()
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
