"""``python -m zee.logtools record|replay|log ...``: the log commands by the path scripts already use (the same as
``zee record|replay|log``). The log tools themselves are the :mod:`zee.log` package."""

import sys

from zee.log.cli import main

if __name__ == "__main__":
    sys.exit(main())
