"""The hal_heri service: the HERI II hand on Zenoh, driven through XBot2's ZeroMQ API.

    python -m services.hal_heri.service --hand heri --protocol tcp --remote-ip 127.0.0.1 \\
        --state-port 5559 --cmd-port 5558 --service-port 5557

Publishes ``zee/<hand>/state`` (the four motors, then the 15 other XBot2 joints), follows
``zee/<hand>/setpoint`` and declares ``zee/<hand>/alive/hal`` until SIGINT/SIGTERM. The Zenoh session
comes from the environment (``ZEE_CONNECT``, ``ZEE_LISTEN``, ``ZEE_MODE``, ``ZEE_ZENOH_CONFIG``; see
:mod:`zee.bus`), else the embedded loopback mesh.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from zee import bus
from zee.cliargs import (
    add_service_arguments,
    integer_between,
    non_negative,
    positive,
)
from zee.errors import ZeeError
from zee.hal import DEFAULT_WATCHDOG_S, add_loop_arguments, serve_from_args
from zee.model.handinput import HandOptions

from .config import HeriConfig
from .hal import HeriHal
from .xbot2.command import ControlMode
from .xbot2.endpoints import DEFAULT_IPC_PATHS, DEFAULT_TCP_PORTS, Endpoints
from .xbot2.heri_ii import HERI_MOTOR_STIFFNESS

log = logging.getLogger("zee.hal_heri")

_MODES = {
    "pos_impedance": int(ControlMode.POS_IMPEDANCE),
    "position": int(ControlMode.POSITION),
    "all": int(ControlMode.ALL),
}


def default_hand_dir() -> Path:
    """``$ZEE_HANDS/heri_II``, else ``../shared/hands/heri_II`` beside the project (DESIGN §9)."""
    corpus = os.environ.get("ZEE_HANDS") or Path(__file__).resolve().parents[3] / "shared" / "hands"
    return Path(corpus) / "heri_II"


tcp_port = integer_between(1, 65535, "a TCP port")


def build_parser() -> argparse.ArgumentParser:
    hands = default_hand_dir()
    p = argparse.ArgumentParser(
        prog="python -m services.hal_heri.service",
        description="HAL of the HERI II hand: zee set-points in, XBot2 zmq_io commands out; XBot2 state "
        "out as zee/<hand>/state. Zenoh session from ZEE_CONNECT / ZEE_LISTEN / ZEE_MODE / ZEE_ZENOH_CONFIG.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--hand", default="heri", help="hand id (one Zenoh key chunk)")
    p.add_argument("--urdf", type=Path, default=hands / "heri_II.urdf", help="hand URDF (limits, couplings)")
    p.add_argument("--srdf", type=Path, default=hands / "heri_II.srdf", help="hand SRDF (passive joints, fingers)")
    HandOptions.add_arguments(p)
    g = p.add_argument_group("XBot2 connection (spec §2.2)")
    g.add_argument("--protocol", choices=("tcp", "ipc"), default="ipc", help="transport; zmq_io defaults to ipc")
    g.add_argument("--remote-ip", default="localhost", help="tcp: host running XBot2")
    g.add_argument("--state-port", type=tcp_port, default=DEFAULT_TCP_PORTS["state"], help="tcp: state stream port")
    g.add_argument("--cmd-port", type=tcp_port, default=DEFAULT_TCP_PORTS["cmd"], help="tcp: command stream port")
    g.add_argument("--service-port", type=tcp_port, default=DEFAULT_TCP_PORTS["service"], help="tcp: service port")
    g.add_argument("--ipc-state-path", default=DEFAULT_IPC_PATHS["state"], help="ipc: state stream path")
    g.add_argument("--ipc-cmd-path", default=DEFAULT_IPC_PATHS["cmd"], help="ipc: command stream path")
    g.add_argument("--ipc-service-path", default=DEFAULT_IPC_PATHS["service"], help="ipc: service path")
    c = p.add_argument_group("control")
    c.add_argument("--rate", type=positive, default=500.0, help="HAL loop rate in Hz")
    c.add_argument(
        "--watchdog", type=positive, default=DEFAULT_WATCHDOG_S, help="seconds without set-points before holding"
    )
    c.add_argument(
        "--ctrl-mode",
        choices=sorted(_MODES),
        default="pos_impedance",
        help="XBot2 control mode sent with every row (pos_impedance = 25)",
    )
    c.add_argument("--stiffness", type=non_negative, default=HERI_MOTOR_STIFFNESS, help="Nm/rad sent per motor")
    c.add_argument("--damping", type=non_negative, default=0.0, help="Nm·s/rad sent per motor")
    c.add_argument(
        "--extra-source",
        choices=("model", "xbot2"),
        default="model",
        help="mimic-follower positions from the hand model's couplings or as XBot2 reports them",
    )
    s = p.add_argument_group("supervision")
    s.add_argument("--health-period", type=positive, default=1.0, help="seconds between health calls")
    s.add_argument("--service-timeout", type=positive, default=1.0, help="seconds per service call")
    s.add_argument("--stale-cycles", type=int, default=25, help="cycles without a new state before xbot2_stale")
    s.add_argument(
        "--lost-after",
        type=positive,
        default=0.5,
        help="seconds without a valid state before xbot2_lost and a reconnect",
    )
    p.add_argument("--stats", action="store_true", help="print loop statistics as one JSON line on exit")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_loop_arguments(p)
    add_service_arguments(p)
    return p


def endpoints_from_args(args: argparse.Namespace) -> Endpoints:
    if args.protocol == "tcp":
        return Endpoints.tcp(
            args.remote_ip, state_port=args.state_port, cmd_port=args.cmd_port, service_port=args.service_port
        )
    return Endpoints.ipc(args.ipc_state_path, args.ipc_cmd_path, args.ipc_service_path)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format="%(asctime)s hal_heri %(levelname)s %(message)s"
    )
    if args.stale_cycles < 1:
        log.error("--stale-cycles must be >= 1")
        return 2
    try:
        bus.validate_hand_id(args.hand)
        model = HandOptions.from_args(args).load(args.urdf, args.srdf)
        config = HeriConfig(
            endpoints=endpoints_from_args(args),
            stiffness=args.stiffness,
            damping=args.damping,
            ctrl_mode=_MODES[args.ctrl_mode],
            stale_cycles=args.stale_cycles,
            lost_after_s=args.lost_after,
            health_period_s=args.health_period,
            service_timeout_s=args.service_timeout,
            extra_source=args.extra_source,
        )
        hal = HeriHal(args.hand, model, config, rate_hz=args.rate, watchdog_s=args.watchdog)
    except (ZeeError, OSError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    return serve_from_args(hal, args)


if __name__ == "__main__":
    sys.exit(main())
