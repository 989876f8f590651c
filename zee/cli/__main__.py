"""``python -m zee.cli ARGS``: the `zee` command."""

import sys

from zee.cli.parser import main

sys.exit(main())
