"""The `zee` command line, one module per command group (`zee.cli.parser` puts them together)."""

from zee.cli.parser import main

__all__ = ["main"]
