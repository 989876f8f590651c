"""``zee record`` (and ``python -m zee.recorder record``): record until a signal, print the final status."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence

import msgspec

from zee import bus
from zee.cliargs import add_session_arguments, key_space_from_args, non_negative, open_session_from_args, positive
from zee.log.recorder import DEFAULT_QUEUE, DEFAULT_QUEUE_BYTES, QUEUE_ITEM_BYTES, Recorder
from zee.log.writer import WriterOptions

DEFAULT_SPLIT_MB = 64.0  # `zee record` (and so `zee up`) rotates files at this size ...
DEFAULT_BUDGET_MB = 2000.0  # ... and keeps its logs within this total


def cmd_record(args: argparse.Namespace) -> int:
    """``zee record``: record until SIGINT/SIGTERM (or ``--duration``); prints the final status as JSON."""
    try:
        options = WriterOptions(
            store=args.format,
            compression=args.compression,
            zstd_level=args.zstd_level,
            chunk_size=int(args.chunk_size * 1024),
            flush_interval_s=args.flush_interval,
            split_bytes=int(args.split_size * 1e6) if args.split_size else None,
            split_seconds=args.split_time,
            budget_bytes=int(args.budget * 1e6) if args.budget else None,
        )
        if args.queue < 1:
            raise ValueError("--queue must be at least 1")
    except ValueError as e:
        print(f"zee record: {e}", file=sys.stderr)
        return 2
    space = key_space_from_args(args)
    if args.nice:
        # The control loops come first: on a busy host the scheduler should starve the recorder (which
        # buffers) rather than a HAL or a commander.
        os.nice(args.nice)
    stop = bus.StopEvent()
    with bus.stop_on_signals(stop), open_session_from_args(args) as session:
        recorder = Recorder(session, args.output, space=space, options=options, queue_size=args.queue,
                            queue_bytes=int(args.queue_mb * 2**20), keys=args.key or None)
        try:
            if not args.paused:
                try:
                    status = recorder.start()
                except FileExistsError as e:
                    print(f"zee record: {e}", file=sys.stderr)
                    return 2
                print(f"recording to {status.path} (Ctrl-C stops)", file=sys.stderr, flush=True)
            else:
                print(f"paused; start with a query on {space.recorder('start')}", file=sys.stderr, flush=True)
            deadline = time.monotonic() + args.duration if args.duration else None
            while not stop.wait(0.1):
                if deadline is not None and time.monotonic() >= deadline:
                    break
            if args.nice:
                _restore_priority()
            final = recorder.stop()
        finally:
            recorder.close()
    sys.stdout.buffer.write(msgspec.json.encode(final) + b"\n")
    sys.stdout.flush()
    return 0


RECORD_EPILOG = """\
The log is MCAP: one channel per key (topic = the Zenoh key), the bus's msgpack payloads with each
type's JSON Schema attached; 'zee log export LOG -o OUT.mcap' writes the JSON copy Foxglove opens
(or record with --format json, Foxglove-readable at once but good for fewer messages per second).
log_time is the receive time, publish_time the message's stamp_ns: their difference is the
latency. Payloads that do not decode are kept as raw bytes on '<key>/@garbage'; liveliness changes
go to 'zee/@liveliness'. Chunks are flushed every --flush-interval seconds, so a crash (even
kill -9) loses at most about that much; 'zee log info' reads such a file up to its last chunk.

Control while running: 'zee/@recorder/start' (payload {"name": "..."} optional),
'zee/@recorder/stop', 'zee/@recorder/status'.
"""


def add_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``record`` to a ``zee`` CLI (see :func:`zee.log.cli.add_commands` for ``replay`` and ``log``)."""
    p = subparsers.add_parser(
        "record",
        help="record all zee traffic to MCAP (Foxglove-readable)",
        description="Record every zee/** message and liveliness change to MCAP files until Ctrl-C, "
        "SIGTERM or --duration. Prints the final status as JSON on stdout.",
        epilog=RECORD_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-o", "--output", default="recordings", metavar="PATH",
                   help="directory for the logs (named zee-<UTC time>.mcap), or a .mcap file (default recordings/)")
    p.add_argument("--key", action="append", metavar="KEYEXPR",
                   help="record only these key expressions (repeatable; default <base>/**)")
    p.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds")
    p.add_argument("--paused", action="store_true", help="wait for a zee/@recorder/start query before recording")
    p.add_argument("--split-size", type=non_negative, default=DEFAULT_SPLIT_MB, metavar="MB",
                   help=f"start a new file (<name>_001.mcap, ...) every MB megabytes (default {DEFAULT_SPLIT_MB:g}; "
                   "0: never)")
    p.add_argument("--budget", type=non_negative, default=DEFAULT_BUDGET_MB, metavar="MB",
                   help=f"keep the recorder's logs in the output directory within MB megabytes: at each new file the "
                   f"oldest zee-*.mcap logs (and earlier parts of this recording) are deleted (default "
                   f"{DEFAULT_BUDGET_MB:g}; 0: keep everything)")
    p.add_argument("--split-time", type=positive, metavar="S", help="start a new file every S seconds")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd", help="chunk compression")
    p.add_argument("--zstd-level", type=int, default=3, metavar="N",
                   help="zstd level 1..19: lower is faster, higher is smaller (default 3)")
    p.add_argument("--chunk-size", type=positive, default=256, metavar="KIB",
                   help="uncompressed chunk size (default 256 KiB)")
    p.add_argument("--flush-interval", type=positive, default=0.5, metavar="S",
                   help="close and flush a chunk at least this often: the most a crash loses (default 0.5)")
    p.add_argument("--format", choices=("msgpack", "json"), default="msgpack",
                   help="message encoding in the log: msgpack (the bus bytes, fastest; default; 'zee log export' "
                   "makes a Foxglove-readable JSON copy) or json (Foxglove-readable as recorded, slower)")
    p.add_argument("--nice", type=int, default=10, metavar="N",
                   help="lower this process's CPU priority by N (default 10) so that on a busy host control loops "
                   "win; measured on 2 cores while recording 20 000 msg/s: control-path p99 about 0.4 ms instead "
                   "of 1.1 ms. 0 keeps the priority")
    p.add_argument("--queue", type=int, default=DEFAULT_QUEUE, metavar="N",
                   help=f"samples buffered between Zenoh and the writer before dropping (default {DEFAULT_QUEUE})")
    p.add_argument("--queue-mb", type=positive, default=DEFAULT_QUEUE_BYTES / 2**20, metavar="MIB",
                   help=f"memory of the samples buffered between Zenoh and the writer (payloads + {QUEUE_ITEM_BYTES} B "
                   f"each) before dropping (default {DEFAULT_QUEUE_BYTES / 2**20:g} MiB)")
    add_session_arguments(p, prefix=True)
    p.set_defaults(run=cmd_record)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m zee.recorder record ...`` (the same as ``zee record``)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    parser = argparse.ArgumentParser(prog="zee")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_commands(sub)
    args = parser.parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    return run(args)


def _restore_priority() -> None:
    """Back to normal priority for every thread (Linux nice is per thread), where permitted (CAP_SYS_NICE, e.g. root
    in a container): a stopping recorder must leave within its deadline rather than yield to control loops, and on
    a saturated host a nice-10 process gets about 1 % of a core."""
    with contextlib.suppress(OSError):
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, int(tid), 0)


def exit_now(code: int) -> None:
    """Leave without the interpreter's teardown: the files are closed and the session too, and at ``--nice 10`` on a
    busy host the teardown alone (freeing every module) took 2-3 s after SIGTERM."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
