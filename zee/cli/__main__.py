"""``python -m zee.cli ARGS``: the `zee` command."""

import sys

from zee.cli.parser import main

if __name__ == "__main__":  # imported (pkgutil walks, docs tools), it runs nothing
    sys.exit(main())
