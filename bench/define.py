"""The cost of one `rpc/define` as definitions pile up: the first against the last of 3000, end to end.

    python bench/define.py --definitions 3000 --baseline /path/to/another/checkout

A real extractor process (the five-finger hand, a catalog directory so every define is persisted) is asked
over loopback Zenoh, as `zee define` asks it, for one new composed action after another, each built on the
previous one (a chain as deep as there are definitions). Each query is timed from this process (end to end:
request, validation, the definition file, the catalog republished, the reply); the extractor's own CPU time
is read from /proc over the first and the last WINDOW defines. As a shared machine's load drifts over a run,
PAIRED more defines then alternate with the first PAIRED of a second hand of the same extractor that has no
definitions: both under the same load. Runs are made twice, without and then with a latched catalog
subscriber in this process (as a commander holds one), since a subscriber makes every republished catalog
travel. With ``--baseline`` (a source tree, e.g. main exported with ``git archive``) the same runs are made
with that tree's extractor, alternating, so both see the same load.

Last line: one JSON object: per tree and subscriber mode, ``first_ms``/``last_ms`` (median end-to-end time of
the first and last 50 defines), ``ratio`` (last/first), ``cpu_first_ms``/``cpu_last_ms`` (extractor CPU per
define over the first and last WINDOW), ``cpu_ratio``, ``paired_full_ms``/``paired_fresh_ms`` (median of the
alternating defines, with all definitions and with none) and ``paired_ratio``; and the machine load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._load import MachineLoad  # noqa: E402
from schemas.catalog import InnerAction  # noqa: E402
from schemas.custom import ComposedDefinition, Defined, DefinitionRequest  # noqa: E402
from zee import bus  # noqa: E402
from zee.catalog.definitions import definitions_path, read_definitions  # noqa: E402
from zee.hands import bundled  # noqa: E402
from zee.stack import Stack  # noqa: E402

HAND, FRESH = "ff", "fresh"  # the hand defined on, and one with no definitions to compare with
MEDIAN_OF = 50  # defines at each end whose end-to-end median is reported
WINDOW = 200  # defines at each end whose extractor CPU time is summed (clock ticks are 10 ms)
PAIRED = 100  # defines alternating between the two hands at the end


def chained(i: int) -> ComposedDefinition:
    previous = InnerAction(f"c{i - 1}") if i else InnerAction("trig", ["thumb"])
    return ComposedDefinition(f"c{i}", [InnerAction("trig", ["index"]), previous])


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(tree: Path, home: Path, definitions: int, subscriber: bool) -> dict[str, float]:
    """Define ``definitions`` chained actions on a fresh extractor from ``tree``, then PAIRED more alternating
    with the first PAIRED of a second hand; the figures of that run."""
    five = bundled()["five_finger"]
    catalogs = home / "catalogs"
    catalogs.mkdir(parents=True)
    with Stack(bus.free_port(), log_dir=home / "logs", env={"PYTHONPATH": str(tree)}) as stack:
        session = stack.session
        assert session is not None
        service = stack.extractor(*(f"{hand}={five[0]},{five[1]}" for hand in (HAND, FRESH)), catalogs=catalogs)
        stack.wait_ready(HAND, 60, services=("extractor",))
        stack.wait_ready(FRESH, 60, services=("extractor",))
        assert service.process is not None
        pid = service.process.pid
        received = [0]

        def on_catalog(_sample: zenoh.Sample) -> None:
            received[0] += 1

        listener = (bus.declare_latched_subscriber(session, bus.KeySpace().hand(HAND).catalog, on_catalog)
                    if subscriber else None)

        def define(hand: str, i: int) -> float:
            start = time.perf_counter()
            bus.call(session, bus.KeySpace().hand(hand).rpc("define"), DefinitionRequest(chained(i)), Defined,
                     timeout=10)
            return time.perf_counter() - start

        seconds: list[float] = []
        cpu: dict[str, float] = {}
        for i in range(definitions):
            if i == 0:
                cpu["first_start"] = cpu_seconds(pid)
            if i == WINDOW:
                cpu["first_end"] = cpu_seconds(pid)
            if i == definitions - WINDOW:
                cpu["last_start"] = cpu_seconds(pid)
            seconds.append(define(HAND, i))
        cpu["last_end"] = cpu_seconds(pid)
        paired: dict[str, list[float]] = {HAND: [], FRESH: []}
        for i in range(PAIRED):  # the same load for both: one with `definitions` defined, one with none
            paired[HAND].append(define(HAND, definitions + i))
            paired[FRESH].append(define(FRESH, i))
        if listener is not None:
            deadline = time.monotonic() + 10
            while received[0] < definitions + PAIRED and time.monotonic() < deadline:  # the last may be in flight
                time.sleep(0.05)
            listener.undeclare()
    # Stopped cleanly: the definition file holds every definition.
    assert len(read_definitions(definitions_path(catalogs, HAND))) == definitions + PAIRED
    first, last = statistics.median(seconds[:MEDIAN_OF]) * 1e3, statistics.median(seconds[-MEDIAN_OF:]) * 1e3
    cpu_first = (cpu["first_end"] - cpu["first_start"]) / WINDOW * 1e3
    cpu_last = (cpu["last_end"] - cpu["last_start"]) / WINDOW * 1e3
    full, fresh = (statistics.median(paired[h]) * 1e3 for h in (HAND, FRESH))
    figures = {"first_ms": round(first, 3), "last_ms": round(last, 3), "ratio": round(last / first, 2),
               "cpu_first_ms": round(cpu_first, 3), "cpu_last_ms": round(cpu_last, 3),
               "cpu_ratio": round(cpu_last / cpu_first, 2) if cpu_first else float("nan"),
               "paired_full_ms": round(full, 3), "paired_fresh_ms": round(fresh, 3),
               "paired_ratio": round(full / fresh, 2)}
    if subscriber:
        figures["catalogs_received"] = received[0]
    return figures


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--definitions", type=int, default=3000)
    p.add_argument("--baseline", type=Path, help="another source tree whose extractor runs the same, alternating")
    p.add_argument("--modes", default="none,subscriber", help="comma-separated: none, subscriber")
    args = p.parse_args()
    if args.definitions < 2 * WINDOW:
        p.error(f"--definitions must be at least {2 * WINDOW}")
    load = MachineLoad()
    trees = {"this": ROOT, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    result: dict[str, Any] = {"definitions": args.definitions, "median_of": MEDIAN_OF, "cpu_window": WINDOW}
    with tempfile.TemporaryDirectory(prefix="zee-bench-define-") as tmp:
        os.chdir(tmp)  # `python -m` puts the working directory first on the path: the tree is PYTHONPATH's
        os.environ["ZEE_CONFIG_DIR"] = str(Path(tmp) / "config")  # the run's own credentials, not the user's
        for mode in args.modes.split(","):
            for name, tree in trees.items():
                figures = run(tree, Path(tmp) / f"{name}-{mode}", args.definitions, mode == "subscriber")
                result[f"{name}_{mode}"] = figures
                print(f"{name:8} {mode:10} {json.dumps(figures)}", file=sys.stderr, flush=True)
    print(load.describe(), file=sys.stderr)
    print(json.dumps({**result, **load.report()}))


if __name__ == "__main__":
    main()
