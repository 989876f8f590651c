"""The XBot2 ``zmq_io`` server emulator as its own process (the emulator itself is
:mod:`services.hal_heri.xbot2.emulator`)::

    python -m services.hal_heri.emulator --protocol tcp --bind-host 127.0.0.1 \\
        --tcp-state-port 0 --tcp-cmd-port 0 --tcp-service-port 0 --block motor_finger1=1.2

It binds the three server sockets (state PUB, command SUB with CONFLATE, service REP; spec §2),
prints one JSON line ``{"event": "ready", ...}`` with the connectable endpoints on stdout, and runs
the plugin cycle of §2.3 at a fixed period: at most one command, the timeout check, one state
message, at most one service request. Signals: SIGINT/SIGTERM stop cleanly, SIGUSR1 latches the
joint-safety flag, SIGUSR2 clears it (the "local" restore of §7.2).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

import zmq

from .xbot2.emulator import BindEndpoints, EmulatorConfig, EmulatorCore, EmulatorServer
from .xbot2.endpoints import DEFAULT_IPC_PATHS, DEFAULT_TCP_PORTS
from .xbot2.heri_ii import HERI_FILTER_CUTOFF_HZ, HERI_MOTOR_STIFFNESS
from .xbot2.urdf_joints import DEFAULT_EFFORT_LIMIT, DEFAULT_VELOCITY_LIMIT, UrdfError, UrdfJoint, xbot2_joint_order

log = logging.getLogger("xbot2_emulator")


def bind_endpoints(args: argparse.Namespace) -> BindEndpoints:
    if args.protocol == "tcp":

        def tcp(port: int) -> str:
            return f"tcp://{args.bind_host}:{port if port else '*'}"  # port 0: ephemeral

        return BindEndpoints(tcp(args.tcp_state_port), tcp(args.tcp_cmd_port), tcp(args.tcp_service_port))
    return BindEndpoints(f"ipc://{args.ipc_state_path}", f"ipc://{args.ipc_cmd_path}", f"ipc://{args.ipc_service_path}")


def _connectable(endpoint: str) -> str:
    # A wildcard bind reports 0.0.0.0 / [::]; print an address a local client can connect to.
    return endpoint.replace("tcp://0.0.0.0:", "tcp://127.0.0.1:").replace("tcp://[::]:", "tcp://[::1]:")


def _default_urdf() -> Path:
    env = os.environ.get("ZEE_HERI_URDF")
    if env:
        return Path(env)
    # The shared hand corpus sits next to the project root (DESIGN §9; $ZEE_HANDS as the tests
    # use it); it is read from there, never copied into the project.
    corpus = os.environ.get("ZEE_HANDS") or Path(__file__).resolve().parents[3] / "shared" / "hands"
    return Path(corpus) / "heri_II" / "heri_II.urdf"


def _parse_block(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        pos = float(value)
    except ValueError:
        pos = math.nan
    if not sep or not name or not math.isfinite(pos):
        raise argparse.ArgumentTypeError(f"expected JOINT=POSITION, got {text!r}")
    return name, pos


def _positive_ms(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0.1 <= value <= 1000.0):
        raise argparse.ArgumentTypeError(f"period must be between 0.1 and 1000 ms, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.hal_heri.emulator",
        description="Emulate the XBot2 zmq_io plugin (V3 wire format, V3b services) with HERI II motors.",
    )
    p.add_argument("--protocol", choices=("tcp", "ipc"), default="ipc", help="transport (default ipc, as zmq_io)")
    p.add_argument("--bind-host", default="*", help="tcp bind address (default '*': all interfaces)")
    p.add_argument("--tcp-state-port", type=int, default=DEFAULT_TCP_PORTS["state"], help="0 = ephemeral")
    p.add_argument("--tcp-cmd-port", type=int, default=DEFAULT_TCP_PORTS["cmd"], help="0 = ephemeral")
    p.add_argument("--tcp-service-port", type=int, default=DEFAULT_TCP_PORTS["service"], help="0 = ephemeral")
    p.add_argument("--ipc-state-path", default=DEFAULT_IPC_PATHS["state"])
    p.add_argument("--ipc-cmd-path", default=DEFAULT_IPC_PATHS["cmd"])
    p.add_argument("--ipc-service-path", default=DEFAULT_IPC_PATHS["service"])
    p.add_argument("--period-ms", type=_positive_ms, default=5.0, help="cycle period (5 = nrt_main; 1 also works)")
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--urdf",
        type=Path,
        default=None,
        help="joint list, limits and urdf service text (default: $ZEE_HERI_URDF, else heri_II/heri_II.urdf "
        "in $ZEE_HANDS or ../shared/hands)",
    )
    src.add_argument(
        "--joint-names", default=None, help="comma-separated joint list instead of a URDF (limits ±π, velocity 1)"
    )
    p.add_argument("--srdf", type=Path, default=None, help="srdf service text (default: URDF path with .srdf)")
    p.add_argument("--imu", action="append", default=[], metavar="NAME", help="add an emulated IMU (repeatable)")
    p.add_argument(
        "--block",
        action="append",
        default=[],
        type=_parse_block,
        metavar="JOINT=POS",
        help="an object the joint cannot move past; effort rises against it (repeatable)",
    )
    p.add_argument(
        "--stiffness",
        type=float,
        default=HERI_MOTOR_STIFFNESS,
        help="default motor stiffness reported and used for effort (Nm/rad)",
    )
    p.add_argument("--damping", type=float, default=0.0, help="default damping reported (Nm·s/rad)")
    p.add_argument(
        "--flavour",
        choices=("v3b", "v3a"),
        default="v3b",
        help="service set: v3b (target) or v3a (extra stats services and health fields)",
    )
    p.add_argument("--status-alias", action="store_true", help="also answer the client-only 'status' (§6.4)")
    p.add_argument(
        "--safety-enabled",
        action="store_true",
        help="XBot2 joint safety on: an out-of-limit position reference latches the flag",
    )
    p.add_argument("--filter", action="store_true", help="start with the joint-safety reference filter on")
    p.add_argument("--filter-cutoff-hz", type=float, default=HERI_FILTER_CUTOFF_HZ)
    p.add_argument(
        "--strict-yaml",
        action="store_true",
        help="never answer unparseable requests (like the real server) instead of success: false",
    )
    p.add_argument("--nan-temperatures", action="store_true", help="send NaN in the never-written columns 5-6")
    p.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def build_config(args: argparse.Namespace) -> EmulatorConfig:
    urdf_text = ""
    srdf_text = ""
    if args.joint_names is not None:
        names = [n.strip() for n in args.joint_names.split(",") if n.strip()]
        if not names or len(set(names)) != len(names):
            raise ValueError("--joint-names needs unique, non-empty names")
        joints = [
            UrdfJoint(
                n,
                "revolute",
                "",
                "",
                -math.pi,
                math.pi,
                DEFAULT_VELOCITY_LIMIT,
                DEFAULT_EFFORT_LIMIT,
                0.0,
                0.0,
                None,
                1.0,
                0.0,
            )
            for n in names
        ]
    else:
        urdf_path: Path = args.urdf or _default_urdf()
        urdf_text = urdf_path.read_text(encoding="utf-8")
        joints = xbot2_joint_order(urdf_text)
        srdf_path: Path = args.srdf or urdf_path.with_suffix(".srdf")
        if args.srdf is not None or srdf_path.exists():
            srdf_text = srdf_path.read_text(encoding="utf-8")
    if len(set(args.imu)) != len(args.imu):
        raise ValueError("--imu names must be unique")
    return EmulatorConfig(
        joints=joints,
        urdf_text=urdf_text,
        srdf_text=srdf_text,
        imu_names=sorted(args.imu),  # §4.5: IMU map order, assumed name-sorted
        flavour=args.flavour,
        status_alias=args.status_alias,
        safety_enabled=args.safety_enabled,
        filter_enabled=args.filter,
        filter_cutoff_hz=args.filter_cutoff_hz,
        strict_yaml=args.strict_yaml,
        nan_temperatures=args.nan_temperatures,
        default_stiffness=args.stiffness,
        default_damping=args.damping,
        blocks=dict(args.block),
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr, format="xbot2-emulator %(levelname)s: %(message)s")
    try:
        core = EmulatorCore(build_config(args))
    except (OSError, UrdfError, ValueError) as exc:
        print(f"xbot2-emulator: error: {exc}", file=sys.stderr)
        return 2
    server = EmulatorServer(core, bind_endpoints(args), args.period_ms / 1000.0)

    def on_stop(_signum: int, _frame: FrameType | None) -> None:
        server.request_stop()

    def on_safety(signum: int, _frame: FrameType | None) -> None:
        server.request_safety(signum == signal.SIGUSR1)

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_safety)
    signal.signal(signal.SIGUSR2, on_safety)
    try:
        try:
            bound = server.bind()
        except zmq.ZMQError as exc:
            print(f"xbot2-emulator: error: cannot bind: {exc}", file=sys.stderr)
            return 2
        ready = {
            "event": "ready",
            "pid": os.getpid(),
            "state": _connectable(bound["state"]),
            "command": _connectable(bound["command"]),
            "service": _connectable(bound["service"]),
            "joints": core.n,
            "period_s": server.period_s,
        }
        print(json.dumps(ready), flush=True)
        server.run()
    finally:
        server.close()
    log.info("stopped after %d cycles", core.publish_count)
    return 0


if __name__ == "__main__":
    sys.exit(main())
