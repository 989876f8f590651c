"""`zee extract` and `zee srdf`: the offline commands, a hand's description in, its catalog or SRDF out."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from schemas import ActionCatalog, MultiPinchTight, PinchLoose, PinchTight, SingleJointMultipleTips
from schemas.catalog import DEFAULT_CONTACT_TOLERANCE
from zee import bus
from zee.catalog.source import resolve_hand
from zee.cli.consoles import stderr, stdout
from zee.cliargs import integer_between, positive
from zee.extraction.workers import available_cpus
from zee.hands import DEFAULT_HAND
from zee.model.handinput import HandOptions

if TYPE_CHECKING:
    from zee.model.hand import HandModel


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
    # Drawn when a search ends, with no refresh thread: the search workers are forked from this process, and a
    # thread writing to stderr at that moment would leave its lock held in them.
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=stderr, transient=True, disable=args.quiet, auto_refresh=False,
    ) as progress:
        task = progress.add_task(f"loading {urdf.name}", total=None)
        progress.refresh()
        hand = options.load(urdf, srdf, open_state=args.open_state)

        def report(what: str, done: int, total: int) -> None:
            progress.update(task, description=f"searching {what}", completed=done, total=total, refresh=True)

        result = extract(hand, bus.validate_hand_id(args.hand) if args.hand else None, report,
                         tolerance=args.contact_tolerance, reference_rules=args.reference_rules, workers=args.jobs)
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


def add_commands(sub: Any) -> None:
    """Add `zee extract` and `zee srdf` to the CLI's subparsers."""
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
                   help="SRDF group_state used as the open pose (default: open, in any case; without one, zero "
                   "clamped to the limits)")
    p.add_argument("--contact-tolerance", type=_tolerance, default=DEFAULT_CONTACT_TOLERANCE, metavar="M",
                   help="shapes closer than this touch, and no two links may overlap by more (metres, default "
                   f"{DEFAULT_CONTACT_TOLERANCE}: parallel-gripper pads that close onto each other pinch tightly)")
    p.add_argument("--reference-rules", action="store_true",
                   help="the reference framework's literal rules: trig closes every joint moving only the finger, "
                   "fing/tip flex are the chain's first/last, no self-collision check")
    p.add_argument("-j", "--jobs", type=integer_between(1, 1024, "a number of processes"), default=available_cpus(),
                   metavar="N", help="spread the pinch searches over N processes (default: the CPUs available, "
                   f"{available_cpus()} here); the catalog is the same for any N")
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
