"""Every service that opens a Zenoh session takes the same session options (issue 14: one shared set, `--connect`
included), so any of them can join a mesh on another machine the same way."""

from __future__ import annotations

import contextlib
import importlib
import io

import pytest

from zee.cli.services import SERVICES

# The emulators stand in for hardware (XBot2's ZeroMQ API, a Modbus gripper): they open no Zenoh session.
ZENOH_SERVICES = [name for name in SERVICES if not name.endswith("-emulator")]
SESSION_OPTIONS = ("--connect", "--listen", "--mode", "--port", "--standby")


@pytest.mark.parametrize("name", ZENOH_SERVICES)
def test_every_zenoh_service_takes_the_shared_session_options(name: str) -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        importlib.import_module(SERVICES[name][0]).main(["--help"])
    assert exit_.value.code == 0
    missing = [option for option in SESSION_OPTIONS if option not in out.getvalue().split()]
    assert not missing, f"zee {name} lacks {missing}"
