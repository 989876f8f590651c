"""``zee hal-robotiq``: a Robotiq 2F-85 / 2F-140 on Zenoh, over Modbus RTU or Modbus TCP.

    zee hal-robotiq --port /dev/ttyUSB0                        # RS-485 adapter, 115200 8N1, slave 9
    zee hal-robotiq --tcp 192.168.1.11:502 --model 2f140 robotiq_2f_140=URDF,SRDF
    zee hal-robotiq --port /dev/ttyUSB0 --port 7500            # and the embedded mesh's seed on port 7500

Publishes ``zee/<hand>/state``, follows ``zee/<hand>/setpoint``, declares ``zee/<hand>/alive/hal``. The
Zenoh session comes from the session options every service takes (``--connect``, ``--listen``, ``--mode``,
``--port N``) or the environment (``ZEE_CONNECT``, ``ZEE_LISTEN``, ``ZEE_MODE``, ``ZEE_ZENOH_CONFIG``).
``--port`` is both the serial device (a path) and the seed's port (a number), or ``--device`` for the first.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from zee.cliargs import add_service_arguments, positive
from zee.errors import ZeeError
from zee.hal import DEFAULT_WATCHDOG_S, add_loop_arguments, serve_from_args
from zee.model.handinput import HandOptions

from .emulator import _tcp_address
from .hal import RobotiqConfig, RobotiqHal
from .link import Target
from .registers import BAUDRATE, MODELS, SLAVE_ID

log = logging.getLogger("zee.hal_robotiq")

RATE_HZ = 250.0  # the base loop: above what RTU at 115200 baud sustains (~4 ms a cycle), light for TCP


def default_source(model: str) -> str:
    """The corpus description of ``model`` as HAND=URDF,SRDF ($ZEE_HANDS, else ../shared/hands)."""
    root = Path(__file__).resolve().parents[3] / "shared"
    hands = Path(os.environ.get("ZEE_HANDS") or root / "hands")
    if model == "2f140":
        d = hands / "robotiq_2f_140"
        return f"robotiq_2f_140={d / 'robotiq_2f_140.urdf'},{d / 'robotiq_2f_140.srdf'}"
    wild = Path(os.environ.get("ZEE_HANDS_WILD") or root / "hands-wild")
    return f"robotiq_2f85={wild / 'robotiq_2f85/robotiq_description/urdf/robotiq_2f_85_gripper.urdf.xacro'}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zee hal-robotiq", description="HAL of a Robotiq 2F-85 / 2F-140 gripper over "
                                "Modbus RTU (--port DEVICE or --device DEVICE) or Modbus TCP (--tcp).")
    p.add_argument("hand", nargs="?", metavar="HAND", help="HAND=URDF[,SRDF] (default: the corpus description of "
                   "--model)")
    HandOptions.add_arguments(p)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--device", metavar="DEVICE", help="serial device of the RS-485 adapter (also --port DEVICE)")
    where.add_argument("--tcp", metavar="HOST:PORT", type=_tcp_address, help="Modbus TCP endpoint")
    p.add_argument("--model", choices=sorted(MODELS), default="2f85")
    p.add_argument("--slave-id", type=int, default=SLAVE_ID)
    p.add_argument("--baudrate", type=int, default=BAUDRATE)
    p.add_argument("--rate", type=positive, default=RATE_HZ, help="HAL loop rate in Hz")
    p.add_argument("--watchdog", type=positive, default=DEFAULT_WATCHDOG_S)
    p.add_argument("--timeout", type=positive, default=0.035, help="seconds per Modbus transaction")
    p.add_argument("--lost-after", type=positive, default=0.07, help="seconds without a valid answer → link lost")
    p.add_argument("--reactivate", action="store_true", help="activate again after a major gripper fault")
    p.add_argument("--stats", action="store_true", help="print loop statistics as one JSON line on exit")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_loop_arguments(p)
    add_service_arguments(p, device="device")
    return p


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.device is None) == (args.tcp is None):  # --port DEVICE bypasses the group: check here
        parser.error("give the gripper's link: a serial device (--port DEVICE or --device DEVICE) or --tcp "
                     "HOST:PORT, not both")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    from zee.catalog.source import HandSource

    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s hal_robotiq %(levelname)s %(message)s")
    try:
        # The 2F-85's description has no SRDF: the hand model infers its two fingers.
        hand_id, model = HandSource.parse(args.hand or default_source(args.model)).load(HandOptions.from_args(args))
        target = (Target(port=args.device, baudrate=args.baudrate, slave_id=args.slave_id) if args.device else
                  Target(host=args.tcp[0], tcp_port=args.tcp[1], slave_id=args.slave_id))
        config = RobotiqConfig(target=target, model=args.model, timeout_s=args.timeout, lost_after_s=args.lost_after,
                               reactivate_after_fault=args.reactivate)
        hal = RobotiqHal(hand_id, model, config, rate_hz=args.rate, watchdog_s=args.watchdog)
    except (ZeeError, OSError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    return serve_from_args(hal, args, lambda: {"modbus_cycles": hal.cycles, "modbus_writes": hal.writes,
                                               "reconnects": hal.reconnects, "errors": hal.errors})


if __name__ == "__main__":
    sys.exit(main())
