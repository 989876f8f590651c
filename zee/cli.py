"""The `zee` command line. Machine-readable output goes to stdout, progress and messages to stderr."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import threading
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import zenoh
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from schemas import ActionCatalog, MultiPinchTight, PinchLoose, PinchTight, SingleJointMultipleTips
from schemas.catalog import DEFAULT_CONTACT_TOLERANCE, ActionListing
from schemas.messages import GoalResult, GoalStatus, GraspGoal
from zee import access, bus, credentials
from zee.catalog.source import resolve_hand
from zee.cliargs import (
    add_session_arguments,
    console,
    embedded_port,
    endpoint_text,
    open_client_session,
    positive,
)
from zee.client import HandClient
from zee.discovery import need, settle, wait_alive
from zee.errors import ZeeError
from zee.exitcodes import EXIT_CODES, EXIT_FAILED, EXIT_OK, EXIT_UNREACHABLE, run_command
from zee.hands import DEFAULT_HAND, bundled
from zee.lifecycle import AlreadyServed
from zee.model.handinput import HandOptions
from zee.stack import Stack, default_catalog_dir, default_log_dir

if TYPE_CHECKING:
    from zee.model.hand import HandModel

stdout: Console = console()
stderr: Console = console(stderr=True)



# --------------------------------------------------------------------------------------------- extract


def _figures(action: object) -> str:
    if isinstance(action, PinchTight):
        c = action.contact
        point = ", ".join(f"{v:+.3f}" for v in c.point)
        return f"contact at ({point}) m, open gap {action.open_distance:.4f} m"
    if isinstance(action, PinchLoose):
        return f"closest {action.closest.distance:.4f} m, open gap {action.open_distance:.4f} m"
    if isinstance(action, MultiPinchTight):
        return "contacts " + ", ".join("–".join(c.elements) for c in action.contacts)
    if isinstance(action, SingleJointMultipleTips):
        return "moves " + ", ".join(action.fingers)
    return ""


def print_hand(hand: HandModel, explain: bool) -> None:
    """Which fingers make the hand and why, and (with --explain) the joints outside it."""
    stdout.print(f"hand {hand.name}: palm {hand.palm}; fingers {', '.join(f.name for f in hand.fingers)}; "
                 f"{'end effector ' + repr(hand.choice.end_effector) + ', ' if hand.choice.end_effector else ''}"
                 f"{hand.choice.reason}", markup=False)
    if hand.outside:
        listed = ", ".join(hand.outside) if explain else f"{len(hand.outside)} joints (--explain lists them)"
        stdout.print(f"outside the hand (held at their open value, never moved): {listed}", markup=False)
    if explain:
        for tip, why in hand.choice.dropped:
            stdout.print(f"not a finger: {tip}: {why}", markup=False)


def print_summary(catalog: ActionCatalog, seconds: float, queries: int, explain: bool) -> None:
    table = Table(title=f"{catalog.hand}: {len(catalog.actions)} actions", title_justify="left")
    for column in ("action", "elements", "targets (rad or m)", "figures"):
        table.add_column(column, overflow="fold")
    for action in catalog.actions:
        targets = "\n".join(f"{j} {v:.4f}" for j, v in action.targets.items())
        table.add_row(action.name, " ".join(action.elements), targets, _figures(action))
    stdout.print(table)
    counts = Counter(a.name for a in catalog.actions)
    stdout.print(", ".join(f"{n} {name}" for name, n in counts.items()) or "no actions")
    stdout.print(f"{len(catalog.rejected)} candidates rejected{'' if explain else ' (--explain lists them)'}; "
                 f"extraction took {seconds:.3f} s with {queries} distance/collision queries")
    if explain and catalog.rejected:
        rejected = Table(title="rejected candidates", title_justify="left")
        for column in ("kind", "elements", "reason"):
            rejected.add_column(column)
        for r in catalog.rejected:
            rejected.add_row(r.kind, " ".join(r.elements), r.reason)
        stdout.print(rejected)
    if explain and catalog.notes:
        notes = Table(title=f"how it was decided ({catalog.rules} rules, contact tolerance "
                      f"{1000 * (catalog.contact_tolerance or 0):.2f} mm)", title_justify="left")
        for column in ("kind", "elements", "note"):
            notes.add_column(column)
        for n in catalog.notes:
            notes.add_row(n.kind, " ".join(n.elements), n.note)
        stdout.print(notes)


def _tolerance(text: str) -> float:
    value = positive(text)
    if value >= 0.01:
        raise argparse.ArgumentTypeError(f"a contact tolerance of {text} m is not below 0.01 m")
    return value


def cmd_extract(args: argparse.Namespace) -> int:
    import time

    from zee.catalog.files import write_catalog
    from zee.extraction.extract import extract, require_actions

    urdf, srdf = resolve_hand(args.urdf, args.srdf)
    options = HandOptions.from_args(args)
    start = time.perf_counter()
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=stderr, transient=True, disable=args.quiet,
    ) as progress:
        task = progress.add_task(f"loading {urdf.name}", total=None)
        hand = options.load(urdf, srdf, open_state=args.open_state)

        def report(what: str, done: int, total: int) -> None:
            progress.update(task, description=f"searching {what}", completed=done, total=total)

        result = extract(hand, bus.validate_hand_id(args.hand) if args.hand else None, report,
                         tolerance=args.contact_tolerance, reference_rules=args.reference_rules)
    seconds = time.perf_counter() - start
    require_actions(hand, result.catalog)  # before anything is written
    if args.output:
        for path in write_catalog(result.catalog, Path(args.output)):
            stderr.print(f"wrote {path}")
    if args.json:
        sys.stdout.buffer.write(msgspec.json.encode(result.catalog) + b"\n")
    else:
        print_hand(hand, args.explain)
        print_summary(result.catalog, seconds, result.queries, args.explain)
    return 0


def cmd_srdf(args: argparse.Namespace) -> int:
    """Write the SRDF zee infers for a URDF (fingers, palm, open pose, adjacent links) for review."""
    from zee.catalog.files import write_atomic

    hand = HandOptions.from_args(args).load(Path(args.urdf), None)
    if args.output:
        write_atomic(Path(args.output), hand.srdf_text)
        stderr.print(f"wrote {args.output}: {len(hand.fingers)} fingers from palm {hand.palm}", markup=False)
    else:
        sys.stdout.write(hand.srdf_text)
    return 0


# ------------------------------------------------------------------------------------------ online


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
                     if (session.info.peers_zid() or session.info.routers_zid())  # zee up's seed is a router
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


def _print_result(result: GoalResult | None, seconds: float) -> int:
    if result is None:
        stderr.print("no result within the timeout")
        return EXIT_UNREACHABLE
    ok = result.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)
    reason = f": {result.reason}" if result.reason else ""
    aperture = f", aperture {result.aperture * 1000:.1f} mm" if result.aperture is not None else ""
    stdout.print(f"{result.status.value}{reason} after {seconds:.2f} s{aperture}", markup=False)
    for joint, value in result.positions.items():
        stdout.print(f"  {joint:40s} {value:+.4f}  effort {result.efforts.get(joint, 0.0):+.3f}")
    return EXIT_OK if ok else EXIT_FAILED


def cmd_grasp(args: argparse.Namespace) -> int:
    import time

    goal = msgspec.convert(
        {"action": args.action, "elements": args.elements, "closure": args.closure, "aperture": args.aperture,
         "max_velocity": args.max_velocity, "max_effort": args.max_effort, "deadline_s": args.deadline,
         "on_stall": args.on_stall},
        GraspGoal,
    )
    with (open_client_session(args) as session,
          HandClient(session, args.hand, bus.KeySpace.from_env(), where=endpoint_text(args)) as client):
        start = time.monotonic()
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f} %"),
                      console=stderr, transient=True) as progress:
            task = progress.add_task(f"{args.hand} {args.action} {' '.join(args.elements)}", total=100)
            goal_id = client.send(goal, lambda f: progress.update(task, completed=f.progress), timeout=args.timeout)
            result = client.wait(goal_id, args.timeout)
        if args.json:
            sys.stdout.buffer.write(msgspec.json.encode(result) + b"\n")
            if result is None:
                return EXIT_UNREACHABLE
            return EXIT_OK if result.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT) else EXIT_FAILED
        return _print_result(result, time.monotonic() - start)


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
                            f"to {goal.aperture * 1000:.0f} mm" if goal.aperture is not None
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


def _extractor(session: zenoh.Session, args: argparse.Namespace, rpc: str | None) -> bus.HandKeys:
    """The hand's keys, once its extractor (and its queryable ``rpc``, else its catalog's) is reachable."""
    keys = bus.KeySpace.from_env().hand(args.hand)
    need(session, f"extractor for {args.hand}", args.timeout, endpoint_text(args), alive=keys.alive("extractor"),
         served=keys.rpc(rpc) if rpc else keys.catalog)
    return keys


def cmd_define(args: argparse.Namespace) -> int:
    from schemas.custom import Defined, DefinitionFile, DefinitionRequest
    from zee.catalog.files import read_structured

    definitions = read_structured(Path(args.file), DefinitionFile).actions
    with open_client_session(args) as session:
        key = _extractor(session, args, "define").rpc("define")
        for definition in definitions:
            request = DefinitionRequest(definition, replace=args.replace)
            reply = bus.call(session, key, request, Defined, timeout=args.timeout)
            where = "persisted" if reply.persisted else "not persisted: the extractor has no catalog directory"
            stdout.print(f"defined {type(reply.action).__struct_config__.tag} '{reply.action.name}' ({where})",
                         markup=False)
    return EXIT_OK


def cmd_undefine(args: argparse.Namespace) -> int:
    from schemas.custom import Undefined, UndefineRequest

    with open_client_session(args) as session:
        key = _extractor(session, args, "undefine").rpc("undefine")
        for name in args.names:
            reply = bus.call(session, key, UndefineRequest(name), Undefined, timeout=args.timeout)
            where = "persisted" if reply.persisted else "not persisted: the extractor has no catalog directory"
            stdout.print(f"undefined '{reply.name}' ({where})", markup=False)
    return EXIT_OK


def cmd_actions(args: argparse.Namespace) -> int:
    with open_client_session(args) as session:
        keys = _extractor(session, args, None)
        catalog = bus.call(session, keys.catalog, None, ActionCatalog, timeout=args.timeout)
    if args.json:
        rows = [{"name": a.name, "kind": type(a).__struct_config__.tag, "elements": list(a.elements),
                 "fingers": _fingers(a)} for a in catalog.actions]
        sys.stdout.buffer.write(msgspec.json.encode(rows) + b"\n")
        return EXIT_OK
    table = Table(title=f"{catalog.hand}: {len(catalog.actions)} actions", title_justify="left")
    for column in ("action", "kind", "elements", "fingers"):
        table.add_column(column)
    for a in catalog.actions:
        table.add_row(a.name, str(type(a).__struct_config__.tag), " ".join(a.elements), " ".join(_fingers(a)))
    stdout.print(table)
    return EXIT_OK


def _fingers(action: object) -> list[str]:
    """The fingers an action moves: its elements, or for a single-joint multi-tip action the tips' fingers."""
    fingers = getattr(action, "fingers", None)
    return list(fingers) if fingers is not None else list(getattr(action, "elements", []))


def cmd_describe(args: argparse.Namespace) -> int:
    from schemas.custom import Described, DescribeRequest

    with open_client_session(args) as session:
        key = _extractor(session, args, "describe").rpc("describe")
        reply = bus.call(session, key, DescribeRequest(args.name, args.elements), Described, timeout=args.timeout)
    if not reply.actions:
        stderr.print(f"hand {args.hand} has no action '{args.name}'", markup=False)
        return EXIT_FAILED
    sys.stdout.buffer.write(msgspec.json.format(msgspec.json.encode(reply.actions), indent=2) + b"\n")
    return 0


def cmd_service(args: argparse.Namespace) -> int:
    module = importlib.import_module(SERVICES[args.command][0])
    return int(module.main(args.arguments))


# Modules that add their own subcommands (each has `add_commands(subparsers)`).
# The modules that add commands of their own, and those commands: a command imports only its own module, as
# their imports (numpy, mcap, viser, ...) cost a fresh `zee grasp` process twice its own start-up.
PLUGGED_COMMANDS = {
    "zee.log.cli": ("record", "replay", "log"),
    "zee.render": ("render",),
    "zee.viewer": ("view",),
    "zee.router": ("router",),
    "zee.fleet": ("ls", "health"),
}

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


# ------------------------------------------------------------------------------------------------ main


def client_arguments(p: argparse.ArgumentParser, timeout: float = 5.0) -> None:
    p.add_argument("--timeout", type=positive, default=timeout, metavar="S",
                   help=f"wait this long for the service to be reachable and to answer (default {timeout:g})")
    add_session_arguments(p)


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

    p = sub.add_parser(
        "extract", help="extract every primitive grasping action of a hand",
        description="Extract the primitive grasping actions (trig, tip/finger flex, pinches, multi-pinches, "
        "single joint multiple tips) of a hand from its URDF and SRDF. Deterministic: the same input gives "
        "byte-identical catalog files.",
    )
    p.add_argument("urdf", nargs="?", help=f"URDF (or .xacro) file, or a bundled hand name (default {DEFAULT_HAND})")
    p.add_argument("srdf", nargs="?", help="SRDF (or .xacro) file (default: fingers inferred from the URDF)")
    p.add_argument("-o", "--output", metavar="DIR", help="write <hand>.catalog.yaml and <hand>.catalog.json here")
    p.add_argument("--json", action="store_true", help="print the catalog as JSON on stdout instead of a summary")
    p.add_argument("--explain", action="store_true", help="also list the rejected candidates and why")
    p.add_argument("--hand", metavar="ID", help="hand id to put in the catalog (default: the URDF robot name)")
    p.add_argument("--open-state", default="open", metavar="NAME",
                   help="SRDF group_state used as the open pose (default: open; else zero clamped to limits)")
    p.add_argument("--contact-tolerance", type=_tolerance, default=DEFAULT_CONTACT_TOLERANCE, metavar="M",
                   help="shapes closer than this touch, and no two links may overlap by more (metres, default "
                   f"{DEFAULT_CONTACT_TOLERANCE}: parallel-gripper pads that close onto each other pinch tightly)")
    p.add_argument("--reference-rules", action="store_true",
                   help="the reference framework's literal rules: trig closes every joint moving only the finger, "
                   "fing/tip flex are the chain's first/last, no self-collision check")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    HandOptions.add_arguments(p)
    p.set_defaults(run=cmd_extract)

    p = sub.add_parser(
        "srdf", help="write the SRDF zee infers for a URDF, to review and edit",
        description="Infer the hand from the URDF's kinematic tree (the palm is where two or more moving chains "
        "branch towards tips with geometry; the fingers are those chains, named after their tip links) and write "
        "it as a MoveIt-style SRDF: finger chain groups, an end-effector group, an open group state and "
        "disable_collisions for adjacent links. Extracting with it gives the same catalog as without it.",
    )
    p.add_argument("urdf", help="URDF (or .xacro) file")
    p.add_argument("-o", "--output", metavar="FILE", help="write it here (default: stdout)")
    HandOptions.add_arguments(p)
    p.set_defaults(run=cmd_srdf)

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

    p = sub.add_parser("grasp", help="command a hand by action name and closure",
                       description="Send a grasp goal to a hand, show its progress and print the result. "
                       "Exit code 0 when it succeeded or holds an object.")
    p.add_argument("hand", help="hand id")
    p.add_argument("action", help="action name, e.g. trig, pinch_tight, multi_pinch_tight_3")
    p.add_argument("--elements", nargs="*", default=[], metavar="E", help="fingers (or the joint) of the action")
    amount = p.add_mutually_exclusive_group()
    amount.add_argument("--closure", type=float, metavar="PERCENT", help="0 (open) to 100 (action pose)")
    amount.add_argument("--aperture", type=float, metavar="METRES", help="tip-tip distance, for pinches")
    p.add_argument("--max-velocity", type=float, metavar="RAD_S", help="cap every joint's velocity")
    p.add_argument("--max-effort", type=float, metavar="NM", help="cap every joint's effort")
    p.add_argument("--deadline", type=float, metavar="S", help="give up after this many seconds")
    p.add_argument("--on-stall", choices=["succeed", "abort", "hold"], default="succeed",
                   help="when the hand stalls on an object (default: succeed as holding_object)")
    p.add_argument("--timeout", type=positive, default=60.0, metavar="S",
                   help="wait this long for the commander and for the result")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    add_session_arguments(p)
    p.set_defaults(run=cmd_grasp)

    p = sub.add_parser("define", help="define custom actions on a running hand",
                       description="Send every definition of a YAML or JSON file (the format of "
                       "<hand>.actions.yaml: composed, generic and timed actions) to the hand's extractor, "
                       "which validates, persists and publishes them. Stops at the first refusal.")
    p.add_argument("hand", help="hand id")
    p.add_argument("file", help="definitions file (YAML or JSON)")
    p.add_argument("--replace", action="store_true",
                   help="replace custom actions of the same names (default: refuse a name that exists)")
    client_arguments(p)
    p.set_defaults(run=cmd_define)

    p = sub.add_parser("undefine", help="remove custom actions from a running hand",
                       description="Remove custom actions (validated like a definition: refused while another "
                       "custom action is built on it), persisted atomically and republished in the catalog.")
    p.add_argument("hand", help="hand id")
    p.add_argument("names", nargs="+", metavar="NAME", help="custom action names")
    client_arguments(p)
    p.set_defaults(run=cmd_undefine)

    p = sub.add_parser("describe", help="show an action of a running hand with its resolved targets")
    p.add_argument("hand", help="hand id")
    p.add_argument("name", help="action name")
    p.add_argument("--elements", nargs="*", metavar="E", help="only the instance with these elements")
    client_arguments(p)
    p.set_defaults(run=cmd_describe)

    p = sub.add_parser("actions", help="list the actions of a running hand",
                       description="List the live catalog of a hand (from its extractor): every action's name, "
                       "kind, elements and the fingers it moves.")
    p.add_argument("hand", help="hand id")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    client_arguments(p)
    p.set_defaults(run=cmd_actions)

    for name, (_, summary) in SERVICES.items():
        p = sub.add_parser(name, help=summary, add_help=False, description=summary)
        p.add_argument("arguments", nargs=argparse.REMAINDER, help="see `zee %(prog)s --help`")
        p.set_defaults(run=cmd_service)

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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)

    def run() -> int:
        if argv and argv[0] in SERVICES:  # the service parses its own options (argparse's REMAINDER stops at "-x")
            module = SERVICES[argv[0]][0]
            with _presenting(access.role_of(module)):
                return int(importlib.import_module(module).main(argv[1:]))
        parser = build_parser(argv[0] if argv and not argv[0].startswith("-") else None)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_OK
        command: Callable[[argparse.Namespace], int] = args.run
        return command(args)

    return run_command(run)


if __name__ == "__main__":
    sys.exit(main())
