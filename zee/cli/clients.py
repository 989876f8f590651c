"""The client commands of a running hand: `zee grasp`, `define`, `undefine`, `describe`, `actions`.

Each first waits, within its `--timeout`, for what it needs on the bus (`zee.discovery`), then asks once.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table

from schemas import ActionCatalog
from schemas.messages import GoalResult, GoalStatus, GraspGoal
from zee import bus
from zee.cli.consoles import stderr, stdout
from zee.cliargs import add_session_arguments, endpoint_text, open_client_session, positive
from zee.client import HandClient
from zee.discovery import need
from zee.exitcodes import EXIT_FAILED, EXIT_OK, EXIT_UNREACHABLE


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


def client_arguments(p: argparse.ArgumentParser, timeout: float = 5.0) -> None:
    p.add_argument("--timeout", type=positive, default=timeout, metavar="S",
                   help=f"wait this long for the service to be reachable and to answer (default {timeout:g})")
    add_session_arguments(p)


def add_commands(sub: Any) -> None:
    """Add the client commands to the CLI's subparsers."""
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
