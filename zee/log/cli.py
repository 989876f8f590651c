"""The ``zee`` commands of logs: ``record``, ``replay`` and ``log info|plot|export``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import msgspec

from zee import bus
from zee.cliargs import add_session_arguments, key_space_from_args, non_negative, open_session_from_args
from zee.exitcodes import run_command
from zee.log.dummy import GoalReplay, replay_against_dummy
from zee.log.dummy_setpoints import DummyReplay
from zee.log.export import export_json
from zee.log.files import LogError, log_files
from zee.log.goals import DEFAULT_TOLERANCE
from zee.log.info import format_info, log_info
from zee.log.plot import plot_hand
from zee.log.record import add_commands as add_record_command
from zee.log.replay import REPLAY_PREFIX, live_hands, recorded_hands, replay


def cmd_info(args: argparse.Namespace) -> int:
    info = log_info(args.logs)
    if args.json:
        sys.stdout.buffer.write(msgspec.json.encode(info.to_dict()) + b"\n")
    else:
        print(format_info(info))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    output = args.output or f"{Path(log_files(args.logs)[0]).stem}-{args.hand}.png"
    path = plot_hand(args.logs, args.hand, output, width=args.width, height=args.height, joints=args.joint,
                     space=key_space_from_args(args))
    print(path)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    stats = export_json(args.logs, args.output)
    truncated = [str(f.path) for f in stats.files if f.truncated]
    print(f"wrote {args.output}: {stats.messages} messages ({stats.converted} converted from msgpack)"
          + (f"; recovered from unfinished {', '.join(truncated)}" if truncated else ""), file=sys.stderr)
    return 0


def _table(rows: Sequence[Sequence[str]], right: Sequence[int] = ()) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(v.rjust(w) if i in right else v.ljust(w) for i, (v, w) in enumerate(zip(r, widths, strict=True)))
            .rstrip() for r in rows]


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_goal_replay(r: GoalReplay) -> str:
    """The per-goal table of :func:`replay_goals_against_dummy`."""
    lines = [f"hand {r.hand}: {len(r.goals)} recorded goal requests re-sent to a fresh dummy stack "
             f"({r.description}), tolerance {r.tolerance:g}"]
    rows = [("#", "recorded goal", "at s", "gap err ms", "recorded", "replayed", "max |dq|", "match", "note")]
    for k, c in enumerate(r.goals, 1):
        verdict = ("ok" if c.matches else "MISMATCH") if c.compared else "-"
        if c.missing_joints:
            c_note = f"joints in one result only: {', '.join(c.missing_joints)}"
            note = f"{c.note}; {c_note}" if c.note else c_note
        else:
            note = c.note
        rows.append((str(k), c.goal_id, f"{c.offset_s or 0.0:.3f}", _num(c.spacing_error_ms, "+.1f"),
                     c.recorded_status or "-", c.replayed_status or "-", _num(c.max_position_error, ".4f"),
                     verdict, note))
    lines += _table(rows, right=(0, 2, 3, 6))
    if r.skipped:
        lines.append(f"not re-sent (no request recorded, accepted before the recording): {', '.join(r.skipped)}")
    bad = sum(not c.matches for c in r.compared)
    lines.append(f"{len(r.compared) - bad} of {len(r.compared)} compared goals match"
                 f"; {r.cancels} cancel(s) re-issued; worst send lag {r.max_lag_ms:.1f} ms"
                 + ("" if r.ok else " -> MISMATCH"))
    return "\n".join(lines)


def format_setpoint_replay(r: DummyReplay, hand: str, tolerance: float) -> str:
    """The per-goal table of :func:`replay_setpoints_against_dummy`."""
    lines = [f"hand {hand}: the log has no goal requests (recorded before the commander published them); "
             f"fallback: {r.setpoints} recorded set-points replayed on a dummy HAL, measured positions compared "
             f"at the end of each goal, tolerance {tolerance:g}"]
    rows = [("#", "recorded goal", "recorded", "max |dq|", "match")]
    for k, g in enumerate(r.goals, 1):
        err = g.max_error
        rows.append((str(k), g.goal_id, g.recorded_status or "-", _num(err, ".4f"),
                     "-" if err is None else ("ok" if err <= tolerance else "MISMATCH")))
    lines += _table(rows, right=(0, 3))
    worst = max(r.tracking_rms.values(), default=None)
    lines.append(f"{r.states} dummy states; worst tracking RMS over the run {_num(worst, '.4f')}"
                 + ("" if r.within(tolerance) else " -> MISMATCH"))
    return "\n".join(lines)


def cmd_replay(args: argparse.Namespace) -> int:
    if args.against_dummy:
        if not args.hand:
            raise LogError("--against-dummy needs --hand (and --description unless the hand is a bundled one)")
        result = replay_against_dummy(args.logs, args.hand, args.description or args.hand, speed=args.speed,
                                      obstacle=args.object, tolerance=args.tolerance)
        if isinstance(result, GoalReplay):
            if args.speed != 1.0:
                print("zee replay: --speed is ignored with goal requests: goals replay in real time",
                      file=sys.stderr)
            ok, text = result.ok, format_goal_replay(result)
        else:
            print(f"zee replay: no goal requests of hand {args.hand} in the log (an older log): "
                  "falling back to driving a dummy HAL with the recorded set-points", file=sys.stderr)
            ok, text = result.within(args.tolerance), format_setpoint_replay(result, args.hand, args.tolerance)
        if args.json:
            sys.stdout.buffer.write(msgspec.json.encode(result.to_dict()) + b"\n")
        else:
            print(text)
        return 0 if ok else 1
    files = log_files(args.logs)
    if args.force and not args.live:
        raise LogError("--force only makes sense with --live")
    prefix = None if args.live else args.prefix
    if prefix is not None:
        bus.KeySpace(prefix=prefix)  # a valid key prefix, or a typed error before anything is sent
    stop = bus.StopEvent()
    with bus.stop_on_signals(stop), open_session_from_args(args) as session:
        time.sleep(args.wait)  # let subscribers of the other peers be discovered before the first put
        if args.live and not args.force:
            alive = live_hands(session, recorded_hands(files, args.key))
            if alive:
                print(f"zee replay: refused: the HAL of a recorded hand is alive ({', '.join(alive)}); replaying on "
                      "the live keys would send it the recorded set-points and overwrite its model and catalog. "
                      f"Without --live the log goes out under '{args.prefix}/'; --force replays onto the live "
                      "keys anyway.", file=sys.stderr)
                return 2
        if prefix is not None:
            print(f"zee replay: publishing under '{prefix}/' (e.g. {prefix}/zee/<hand>/state), out of the live key "
                  "space; --live publishes on the recorded keys", file=sys.stderr)
        stats = replay(session, files, speed=args.speed, keys=args.key, include_garbage=args.garbage,
                       restamp=args.restamp, stop=stop, prefix=prefix)
    sys.stdout.buffer.write(msgspec.json.encode(asdict(stats)) + b"\n")
    return 130 if stop.is_set() else 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``record``, ``replay`` and ``log {info,plot,export}`` to a ``zee`` CLI."""
    add_record_command(subparsers)

    p = subparsers.add_parser(
        "replay", help="republish a recorded log on Zenoh (under replay/ unless --live)",
        description="Republish the messages of a log with the recorded pacing (divided by --speed), by default "
        f"under the prefix '{REPLAY_PREFIX}/' (zee/h1/state goes out as {REPLAY_PREFIX}/zee/h1/state), so that a "
        "running stack, its recorder and its clients see none of it. --live publishes on the recorded keys "
        "themselves, and is refused while the HAL of a recorded hand is alive unless --force: the recorded "
        "set-points would reach its motors, and the recorded model and catalog would replace the live ones. "
        "zee messages go out as msgpack, like the services publish them. Prints a JSON summary on stdout.",
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories (parts in order)")
    p.add_argument("--speed", type=non_negative, default=1.0, metavar="X",
                   help="pacing factor: 2 = twice as fast, 0 = as fast as possible (default 1)")
    p.add_argument("--key", action="append", metavar="KEYEXPR",
                   help="replay only keys inside this key expression, e.g. 'zee/*/state' (repeatable)")
    p.add_argument("--garbage", action="store_true", help="also republish payloads recorded as garbage")
    p.add_argument("--restamp", action="store_true", help="shift stamp_ns to the replay time")
    p.add_argument("--wait", type=non_negative, default=1.0, metavar="S",
                   help="seconds to wait for peers before publishing (default 1)")
    p.add_argument("--prefix", default=REPLAY_PREFIX, metavar="PREFIX",
                   help=f"publish every key under PREFIX/ (default {REPLAY_PREFIX})")
    p.add_argument("--live", action="store_true",
                   help="publish on the recorded keys (refused while a recorded hand's HAL is alive)")
    p.add_argument("--force", action="store_true", help="with --live: replay even onto a hand whose HAL is alive")
    g = p.add_argument_group(
        "against the dummy HAL",
        "Start a fresh stack in a private loopback mesh (extractor serving --description as --hand, commander, "
        "services/hal_dummy), re-send the recorded goal requests of that hand in recorded order with their "
        "recorded spacing (a goal preempted in the recording is preempted again; a cancelled one is cancelled "
        "at its recorded result time), and compare each goal's result with the recorded one: same status, "
        "final positions within --tolerance. Prints a per-goal table (or --json); exit code 0 only if every "
        "goal with a recorded result matches, 1 otherwise. Logs recorded before the commander published goal "
        "requests fall back to driving a dummy HAL with the recorded set-points (paced by --speed) and "
        "comparing the measured positions at the end of each goal.")
    g.add_argument("--against-dummy", action="store_true", help="do that instead of republishing")
    g.add_argument("--hand", metavar="ID", help="the recorded hand")
    g.add_argument("--description", metavar="HAND_DESC",
                   help="bundled hand name, or ID=URDF,SRDF (default: --hand as a bundled name)")
    g.add_argument("--object", metavar="SPEC", help="virtual object for the dummy: sphere,R,X,Y,Z or box,...")
    g.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE, metavar="Q",
                   help=f"max |recorded - replayed| final position, rad or m (default {DEFAULT_TOLERANCE:g})")
    g.add_argument("--json", action="store_true", help="print the comparison as JSON instead of a table")
    add_session_arguments(p, prefix=False)  # keys go out exactly as recorded, prefix included
    p.set_defaults(run=cmd_replay)

    p = subparsers.add_parser("log", help="inspect, plot and export recorded logs",
                              description="Inspect, plot and export logs written by 'zee record'.")
    sub = p.add_subparsers(dest="log_command", required=True, metavar="SUBCOMMAND")

    q = sub.add_parser(
        "info", help="channels, counts, rates, time span, seq gaps, latency",
        description="Summarise logs: per channel the type, count, rate, gaps in seq (lost messages), and "
        "the publish-to-record latency. An unfinished file (recorder killed) is reported as TRUNCATED and "
        "read up to its last complete chunk; that is not an error.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories")
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.set_defaults(run=cmd_info)

    q = sub.add_parser(
        "plot", help="PNG of set-point vs measured position per joint, goals shaded",
        description="Plot, for one hand, the set-point and the measured position of every actuated joint "
        "over time, with each goal shaded by outcome (green succeeded, orange cancelled/preempted, red "
        "failed, grey no result) and phase changes of timed actions marked.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories")
    q.add_argument("--hand", required=True, metavar="ID", help="hand id")
    q.add_argument("-o", "--output", metavar="PNG", help="output file (default <log>-<hand>.png)")
    q.add_argument("--width", type=int, default=1600, metavar="PX", help="image width (default 1600)")
    q.add_argument("--height", type=int, default=900, metavar="PX", help="image height (default 900)")
    q.add_argument("--joint", action="append", metavar="NAME", help="plot only these joints (repeatable)")
    q.add_argument("--prefix", default=None, metavar="PREFIX", help="deployment key prefix of the log")
    q.set_defaults(run=cmd_plot)

    q = sub.add_parser(
        "export", help="write one finished JSON log (from msgpack logs, parts, or an unfinished file)",
        description="Convert logs to one finished, indexed MCAP file with JSON messages and inlined JSON "
        "Schemas (opens in Foxglove). Also merges rotated parts and recovers unfinished files.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help=".mcap files or directories")
    q.add_argument("-o", "--output", required=True, metavar="MCAP", help="output file (must not exist)")
    q.set_defaults(run=cmd_export)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m zee.logtools ...`` (an entry module): the same commands as ``zee record|replay|log``."""
    parser = argparse.ArgumentParser(prog="zee")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_commands(sub)
    args = parser.parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    return run_command(lambda: run(args))
