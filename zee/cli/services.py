"""`zee <service>`: a service's process run from the `zee` command, by its module's name.

The modules are imported by name at call time (`importlib`), as `python -m services.x.service` would run them:
the command line depends on no service statically (services -> zee -> schemas), and a client command never
pays for a service's imports.
"""

from __future__ import annotations

import argparse
import importlib
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from zee import access, credentials

SERVICES = {
    "extractor": ("services.extractor.service", "serve hand models and catalogs on Zenoh"),
    "commander": ("services.commander.service", "execute grasp goals for every hand on the key space"),
    "hal-dummy": ("services.hal_dummy.service", "simulate a hand and serve it as a HAL"),
    "hal-mujoco": ("services.hal_mujoco.service", "simulate a hand in MuJoCo physics and serve it as a HAL"),
    "hal-heri": ("services.hal_heri.service", "serve a HERI II hand through XBot2's ZeroMQ API as a HAL"),
    "heri-emulator": ("services.hal_heri.emulator", "emulate XBot2's ZeroMQ API for a HERI II hand"),
    "hal-robotiq": ("services.hal_robotiq.service", "serve a Robotiq 2F-85 / 2F-140 over Modbus RTU or TCP as a HAL"),
    "robotiq-emulator": ("services.hal_robotiq.emulator", "emulate a Robotiq 2F gripper on Modbus RTU (pty) and TCP"),
}


def cmd_service(args: argparse.Namespace) -> int:
    module = importlib.import_module(SERVICES[args.command][0])
    return int(module.main(args.arguments))


@contextmanager
def _presenting(user: str) -> Iterator[None]:
    """A service presents its role's user (unless $ZEE_USER says otherwise) while it runs, and only then: run
    in-process (tests, embedding), it must not leave its role to every later client of the process."""
    before = os.environ.get(credentials.ENV_USER)
    os.environ.setdefault(credentials.ENV_USER, user)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(credentials.ENV_USER, None)


def run_service(argv: Sequence[str]) -> int:
    """`zee SERVICE ARGS...`: the service parses its own options (argparse's REMAINDER stops at "-x")."""
    module = SERVICES[argv[0]][0]
    with _presenting(access.role_of(module)):
        return int(importlib.import_module(module).main(list(argv[1:])))


def add_commands(sub: Any) -> None:
    """Add one command per service to the CLI's subparsers (what they take: `zee SERVICE --help`)."""
    for name, (_, summary) in SERVICES.items():
        p = sub.add_parser(name, help=summary, add_help=False, description=summary)
        p.add_argument("arguments", nargs=argparse.REMAINDER, help="see `zee %(prog)s --help`")
        p.set_defaults(run=cmd_service)
