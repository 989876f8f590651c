"""The consoles of the `zee` command line: machine-readable output goes to stdout, progress and messages to
stderr."""

from __future__ import annotations

from rich.console import Console

from zee.cliargs import console

stdout: Console = console()
stderr: Console = console(stderr=True)
