"""A faithful emulator of XBot2's ``zmq_io`` server (spec §2–§7, V3b; V3a services optional) with
simple HERI II motor dynamics, for tests and benchmarks without the robot.

* :mod:`.config`: what an emulated server is (:class:`EmulatorConfig`).
* :mod:`.core`: the plugin without sockets (:class:`EmulatorCore`), one call per cycle step.
* :mod:`.motors`: the hand it moves; :mod:`.diagnostics`: its command statistics and complaints.
* :mod:`.services`: the services it answers.
* :mod:`.server`: the sockets and the fixed-period loop (:class:`EmulatorServer`).

The process that runs it is ``python -m services.hal_heri.emulator``.
"""

from .config import MAX_REQUEST_BYTES, PLUGIN_NAME, EmulatorConfig, Flavour
from .core import CommandOutcome, EmulatorCore
from .server import BindEndpoints, EmulatorServer

__all__ = [
    "MAX_REQUEST_BYTES",
    "PLUGIN_NAME",
    "BindEndpoints",
    "CommandOutcome",
    "EmulatorConfig",
    "EmulatorCore",
    "EmulatorServer",
    "Flavour",
]
