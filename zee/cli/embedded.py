"""`zee up` and `zee demo`: the embedded stack (extractor, commander, a HAL, the recorder) on loopback."""

from __future__ import annotations

import argparse
import math
import threading
from pathlib import Path
from typing import Any

import zenoh
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from rich.table import Table

from schemas import PinchTight
from schemas.catalog import ActionListing
from schemas.messages import GoalStatus, GraspGoal
from zee import bus
from zee.catalog.source import resolve_hand
from zee.cli.consoles import stderr, stdout
from zee.cliargs import add_session_arguments, embedded_port
from zee.client import HandClient
from zee.discovery import settle, wait_alive
from zee.errors import ZeeError
from zee.exitcodes import EXIT_FAILED, EXIT_OK
from zee.hands import DEFAULT_HAND, bundled
from zee.lifecycle import AlreadyServed
from zee.model.handinput import HandOptions
from zee.stack import Stack, default_catalog_dir, default_log_dir


def _hand_source(args: argparse.Namespace) -> tuple[str, str, HandOptions]:
    """(hand id, service argument, hand options) for `zee up` / `zee demo`. The hand is loaded here first,
    so a bad description fails before any service starts; its id is the robot name unless --hand says."""
    urdf, srdf = resolve_hand(args.urdf, args.srdf)
    options = HandOptions.from_args(args)
    if args.hand:
        hand = bus.validate_hand_id(args.hand)
    elif args.srdf is None and (args.urdf or DEFAULT_HAND) in bundled():  # a bundled hand is named so
        hand = args.urdf or DEFAULT_HAND
    else:
        hand = bus.validate_hand_id(options.load(urdf, srdf).name)
    return hand, f"{hand}={urdf.resolve()}" + (f",{srdf.resolve()}" if srdf is not None else ""), options


def _check_scene(source: str, scene: str | None, options: HandOptions) -> None:
    from zee.physics.scene import hand_in_scene
    from zee.physics.sim import SimHand

    _, model, parsed, path = hand_in_scene(source, scene, options)
    SimHand(model, parsed, path)  # raises the scene's typed error (an object inside the hand, ...)


EXTRACTION_TIMEOUT = 3600.0  # s, a hung extractor; a failed one is reported when it exits


def _start_stack(stack: Stack, args: argparse.Namespace, hand_source: tuple[str, str, HandOptions]) -> str:
    hand, source, options = hand_source
    if args.sim == "mujoco":
        _check_scene(source, args.scene, options)  # a bad scene file starts nothing
    if args.record:
        stack.recorder(Path(args.record))
        stderr.print(f"recording all traffic to {args.record}")
    catalogs = Path(args.catalogs) if args.catalogs else default_catalog_dir()
    stack.extractor(source, catalogs=catalogs, options=options.argv())
    stack.commander()
    if args.hal == "robotiq-emulator":  # a Robotiq 2F emulated on a pseudo terminal
        import tempfile

        tty = Path(tempfile.mkdtemp(prefix="zee-robotiq-")) / "tty"
        stack.robotiq_emulator(rtu=tty, model=args.robotiq_model)
        # The emulator is a Python process on a shared host, not the gripper's microcontroller: give it
        # more time to answer than the defaults (sized for the real link) before calling the link lost.
        stack.hal_robotiq(source, port=tty, model=args.robotiq_model,
                          extra=[*options.argv(), "--timeout", "0.2", "--lost-after", "0.5"])
        hal = "hal_robotiq"
    elif args.sim == "mujoco":
        stack.hal_mujoco(source, scene=args.scene, options=options.argv())
        hal = "hal_mujoco"
    else:
        stack.hal_dummy(source, obstacle=args.object, options=options.argv())
        hal = "hal_dummy"
    logs = f"; logs in {stack.log_dir} (-v shows them here)" if stack.log_dir else ""
    stderr.print(f"starting extractor, commander and {hal} for [bold]{hand}[/] on {bus.loopback(stack.port)} "
                 f"(catalogs and custom actions in {catalogs}{logs}) ...")
    # The first extraction of a big hand takes minutes on a busy machine: no deadline while the extractor
    # process runs (wait_ready raises as soon as it exits), the usual one for the services after it.
    with stderr.status(f"extracting the primitives of {hand} (once: the catalog is kept in {catalogs})"):
        stack.wait_ready(hand, timeout=EXTRACTION_TIMEOUT, services=("extractor",))
    stack.wait_ready(hand, timeout=60)
    if args.hal == "robotiq-emulator":
        stack.wait_controllable(hand, timeout=60)  # the gripper activates first
    return hand


def _stack(args: argparse.Namespace, stop: threading.Event | None, hand: str) -> Stack:
    return Stack(embedded_port(args), log_dir=None if args.verbose else default_log_dir(), stop_event=stop,
                 listen=list(args.listen or []), connect=list(args.connect or []), hands=[hand])


def _busy(args: argparse.Namespace, exc: bus.PortInUse) -> ZeeError:
    """Why the seed's port is taken: the hand already up there (named), or something else (the one line)."""
    port = embedded_port(args)
    hand = _hand_source(args)[0]
    keys = bus.KeySpace.from_env().hand(hand)
    probe = bus.embedded_config(port, seed=False)
    probe["transport"]["unicast"] = {"open_timeout": 500}  # a port that speaks no Zenoh: give up soon
    try:
        with bus.open_session(probe) as session:
            settle(session, timeout=1.0)
            alive = [s for s in ("extractor", "commander", "hal")
                     if bus.linked(session)  # a peer, or zee up's seed, a router
                     and wait_alive(session, keys.alive(s), 0.3)]
    except zenoh.ZError:
        return exc
    if not alive:
        return exc
    return AlreadyServed(f"hand {hand} is already up on {bus.loopback(port)} ({', '.join(alive)} alive; `zee ls` "
                         "lists them): stop that `zee up` first, or start another with --port N")


def cmd_up(args: argparse.Namespace) -> int:
    # Signals are caught from the start: a Ctrl-C at any moment stops what has started, and only that.
    with bus.stop_on_signals() as stop:
        try:
            source = _hand_source(args)
            with _stack(args, stop, source[0]) as stack:
                hand = _start_stack(stack, args, source)
                stderr.print(f"up: hand [bold]{hand}[/] is ready. Try:  zee grasp {hand} trig --elements <finger> "
                             "--closure 60   (Ctrl-C stops everything)")
                died = stack.supervise()
        except bus.PortInUse as exc:
            raise _busy(args, exc) from None
    if died:
        stderr.print(f"zee up: {died}; stopped the stack", markup=False)
        return EXIT_FAILED
    return EXIT_OK


DEMO_APERTURE = 0.02  # m


def demo_goals(catalog: ActionListing, open_gaps: dict[tuple[str, ...], float] | None = None) -> list[GraspGoal]:
    """A short tour of a hand: every trig, one of each other primitive, a pinch by aperture, then open.
    The pinch goes to 20 mm, or to half its open gap (`open_gaps`: elements -> metres) where the tips open
    less than that (LEAP's index-middle pinch opens to 10 mm)."""
    goals: list[GraspGoal] = []
    seen: set[str] = set()
    for action in catalog.actions:
        if action.kind == "trig" or action.name not in seen:
            seen.add(action.name)
            goals.append(GraspGoal(action.name, action.elements, closure=100.0))
            if action.kind == "pinch_tight":
                gap = (open_gaps or {}).get(tuple(action.elements), math.inf)
                aperture = DEMO_APERTURE if gap > DEMO_APERTURE else round(gap / 2, 4)
                goals.append(GraspGoal(action.name, action.elements, aperture=aperture))
            goals.append(GraspGoal(action.name, action.elements, closure=0.0))
    return goals


def _open_gaps(catalogs: Path, hand: str) -> dict[tuple[str, ...], float]:
    """elements -> tip distance at the open pose, for the tight pinches of the catalog the extractor wrote."""
    from zee.catalog.files import catalog_paths, read_catalog

    try:
        catalog = read_catalog(catalog_paths(catalogs, hand)[1])
    except ZeeError:
        return {}
    return {tuple(a.elements): max(a.aperture.aperture) for a in catalog.actions if isinstance(a, PinchTight)}


def cmd_demo(args: argparse.Namespace) -> int:
    import time

    if args.record and args.record.endswith(".mcap"):
        Path(args.record).unlink(missing_ok=True)
    try:
        source = _hand_source(args)
        with _stack(args, None, source[0]) as stack:
            with bus.stop_on_signals() as stop:  # start-up: a Ctrl-C stops what has started
                stack.stop_event = stop
                hand = _start_stack(stack, args, source)
            stack.stop_event = None
            assert stack.session is not None
            with HandClient(stack.session, hand) as client:
                table = Table(title=f"zee demo on {hand}", title_justify="left")
                for column in ("goal", "result", "seconds"):
                    table.add_column(column)
                failures = 0
                catalogs = Path(args.catalogs) if args.catalogs else default_catalog_dir()
                goals = demo_goals(client.actions(), _open_gaps(catalogs, hand))
                with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                              console=stderr, transient=True) as progress:
                    task = progress.add_task("grasps", total=len(goals))
                    for goal in goals:
                        what = f"{goal.action} {' '.join(goal.elements)} " + (
                            f"to {goal.aperture * 1000:.1f} mm" if goal.aperture is not None
                            else f"{goal.closure:.0f} %")
                        progress.update(task, description=what)
                        start = time.monotonic()
                        try:
                            result = client.grasp(goal, timeout=30)
                            outcome = f"{result.status.value} {result.reason}".strip() if result else "no result"
                            if result is not None and result.aperture is not None:
                                outcome += f" (aperture {result.aperture * 1000:.1f} mm)"
                            failures += result is None or result.status not in (GoalStatus.SUCCEEDED,
                                                                                GoalStatus.HOLDING_OBJECT)
                        except bus.RpcError as exc:
                            outcome, failures = f"rejected: {exc}", failures + 1
                        table.add_row(what, outcome, f"{time.monotonic() - start:.2f}")
                        progress.advance(task)
                stdout.print(table)
    except bus.PortInUse as exc:
        raise _busy(args, exc) from None
    if args.record:
        from zee.log.info import log_info

        info = log_info([args.record])
        missing = sum(c.missing for c in info.channels.values())
        stdout.print(f"log {args.record}: {info.messages} messages on {len(info.channels)} channels over "
                     f"{info.duration_s:.1f} s, {missing} missing by sequence number "
                     f"(details: zee log info {args.record}; Foxglove copy: zee log export {args.record} -o OUT.mcap)",
                     markup=False, highlight=False)
    return EXIT_FAILED if failures else EXIT_OK


def stack_arguments(p: argparse.ArgumentParser, record: str) -> None:
    p.add_argument("urdf", nargs="?", help=f"URDF (or .xacro), or a bundled hand name (default {DEFAULT_HAND})")
    p.add_argument("srdf", nargs="?", help="SRDF file (default: fingers inferred from the URDF)")
    p.add_argument("--hand", metavar="ID", help="hand id on the key space (default: the URDF robot name)")
    HandOptions.add_arguments(p)
    p.add_argument("--object", metavar="SPEC", help="virtual object for the dummy hand: sphere,R,X,Y,Z or "
                   "box,SX,SY,SZ,X,Y,Z (metres, hand frame)")
    p.add_argument("--catalogs", metavar="DIR", help="read/write catalog files and custom actions "
                   f"(<hand>.actions.yaml) here (default {default_catalog_dir()})")
    p.add_argument("-v", "--verbose", action="store_true",
                   help=f"services log here, not to files in {default_log_dir()}")
    add_session_arguments(p)
    p.add_argument("--sim", choices=["dummy", "mujoco"], default="dummy",
                   help="simulated hand: hal_dummy (kinematic) or hal_mujoco (physics); default dummy")
    p.add_argument("--scene", metavar="FILE", help="scene for --sim mujoco: a file or a shipped scene's name")
    p.add_argument("--hal", choices=("dummy", "robotiq-emulator"), default="dummy",
                   help="the HAL: a simulated hand (--sim, default), or hal_robotiq on an emulated Robotiq 2F")
    p.add_argument("--robotiq-model", choices=("2f85", "2f140"), default="2f85",
                   help="the Robotiq model emulated with --hal robotiq-emulator (default 2f85)")
    p.add_argument("--record", default=record, metavar="PATH", help="record all traffic to MCAP: a .mcap "
                   f"file (replaced if present) or a directory (default {record})")
    p.add_argument("--no-record", dest="record", action="store_const", const=None, help="do not record")


def add_commands(sub: Any) -> None:
    """Add `zee up` and `zee demo` to the CLI's subparsers."""
    p = sub.add_parser("up", help="start extractor, commander and a dummy hand on loopback",
                       description="Start the embedded stack (extractor, commander, hal_dummy, each its own "
                       "process, peer mode on loopback) and keep it running until Ctrl-C.")
    stack_arguments(p, record="recordings")
    p.set_defaults(run=cmd_up)

    p = sub.add_parser("demo", help="start the embedded stack and run a tour of grasps",
                       description="Start the embedded stack on a bundled hand (or a given one), run every "
                       "trig and one of each other primitive, print the results and stop.")
    stack_arguments(p, record="zee-demo.mcap")
    p.set_defaults(run=cmd_demo)
