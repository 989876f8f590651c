"""The `zee` command: its parser, made of each command group's `add_commands`, and `main`.

The groups: `zee.cli.offline` (extract, srdf), `zee.cli.embedded` (up, demo), `zee.cli.clients` (grasp,
define, undefine, describe, actions), `zee.cli.services` (one command per service process) and the plugged
modules below, which are imported only for their own commands.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from zee.cli import clients, embedded, offline, services
from zee.cli.consoles import stdout
from zee.exitcodes import EXIT_CODES, EXIT_OK, run_command
from zee.hands import bundled

# The modules that add commands of their own, and those commands: a command imports only its own module, as
# their imports (numpy, mcap, viser, ...) cost a fresh `zee grasp` process twice its own start-up.
PLUGGED_COMMANDS = {
    "zee.log.cli": ("record", "replay", "log"),
    "zee.render": ("render",),
    "zee.viewer": ("view",),
    "zee.router": ("router",),
    "zee.fleet": ("ls", "health"),
}


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("zee")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Every command's parser, or, given the ``command`` to run, the built-in ones and only that command's
    plugged module (any word that is no command gets them all, for argparse to list)."""
    parser = argparse.ArgumentParser(
        prog="zee",
        description="zee: hardware-agnostic control of robotic grippers and hands. Extract the primitive "
        "grasping actions of a hand from its URDF + SRDF, and command any hand by action name and closure.",
        epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"zee {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for group in (offline, embedded, clients, services):
        group.add_commands(sub)

    plugged = [m for m, commands in PLUGGED_COMMANDS.items() if command is None or command in commands]
    for module in plugged:
        importlib.import_module(module).add_commands(sub)

    p = sub.add_parser("hands", help="list the bundled hand descriptions")
    p.set_defaults(run=cmd_hands)
    if command is not None and command not in sub.choices:
        return build_parser()
    return parser


def cmd_hands(args: argparse.Namespace) -> int:
    stdout.print("\n".join(f"{name}: {urdf}" for name, (urdf, _) in bundled().items()))
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)

    def run() -> int:
        if argv and argv[0] in services.SERVICES:
            return services.run_service(argv)
        parser = build_parser(argv[0] if argv and not argv[0].startswith("-") else None)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_OK
        command: Callable[[argparse.Namespace], int] = args.run
        return command(args)

    return run_command(run)
