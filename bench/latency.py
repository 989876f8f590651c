"""Goal-to-set-point latency: a grasp request sent by a client process until its first set-point arrives in
the HAL process, against the raw Zenoh floor of the same path measured in the same run.

Three processes on loopback: this client, a commander process and a HAL process (the dummy HAL of the
parallel gripper). The HAL process also holds a plain subscriber that stamps, with CLOCK_MONOTONIC (shared by
processes on one host), the first set-point of every goal. The floor is the same path with nothing of zee on
it: a bare query from this process to a bare queryable in the commander process, which puts a bare sample that
a bare subscriber in the HAL process stamps.

Last line: one JSON object with goal_to_setpoint_p50_us, goal_to_setpoint_p99_us, floor_p50_us, floor_p99_us.
Usage: python bench/latency.py [--goals 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.messages import GraspGoal, JointSetpoint  # noqa: E402
from zee import bus  # noqa: E402
from zee.client import HandClient  # noqa: E402
from zee.hands import bundled  # noqa: E402
from zee.stack import Stack  # noqa: E402

HAND = "bench"
FLOOR_QUERY, FLOOR_SAMPLE, TIMES = "bench/floor/query", "bench/floor/sample", "bench/times"


def commander_process() -> None:
    """The commander service plus a bare queryable that puts a bare sample (the floor's middle hop)."""
    from services.commander.service import CommanderService

    with bus.open_session() as session:
        service = CommanderService(session)

        def floor(query: zenoh.Query) -> None:
            session.put(FLOOR_SAMPLE, query.payload.to_bytes())
            query.reply(FLOOR_QUERY, b"")

        queryable = session.declare_queryable(FLOOR_QUERY, floor)
        bus.run_until_signal()
        queryable.undeclare()
        service.close()


def hal_process() -> None:
    """The dummy HAL, and in the same process plain subscribers stamping arrivals."""
    from services.hal_dummy.service import DummyHal
    from zee.hal import HalRunner
    from zee.model.hand import HandModel

    first: dict[str, int] = {}
    floor: dict[int, int] = {}

    def on_setpoint(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        setpoint = msgspec.msgpack.decode(sample.payload.to_bytes(), type=JointSetpoint)
        if setpoint.goal_id is not None and setpoint.goal_id not in first:
            first[setpoint.goal_id] = now

    def on_floor(sample: zenoh.Sample) -> None:
        floor[int(sample.payload.to_bytes())] = time.monotonic_ns()

    hal = DummyHal(HAND, HandModel(*bundled()["parallel_gripper"]))
    with bus.open_session() as session, HalRunner(hal):
        subs = [session.declare_subscriber(bus.KeySpace().hand(HAND).setpoint, on_setpoint),
                session.declare_subscriber(FLOOR_SAMPLE, on_floor)]
        times = session.declare_queryable(
            TIMES, lambda q: q.reply(TIMES, json.dumps({"goals": first, "floor": floor}).encode()))
        bus.run_until_signal()
        times.undeclare()
        for sub in subs:
            sub.undeclare()


def percentiles(values: list[float]) -> tuple[float, float]:
    array = np.array(values)
    return float(np.percentile(array, 50)), float(np.percentile(array, 99))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--goals", type=int, default=1000)
    parser.add_argument("--role", choices=["commander", "hal"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "commander":
        commander_process()
        return 0
    if args.role == "hal":
        hal_process()
        return 0

    os.chdir(ROOT)  # the helper processes run as `python -m bench.latency`
    gripper = bundled()["parallel_gripper"]
    with Stack(bus.free_port(), log_dir=Path(os.environ.get("TMPDIR", "/tmp")) / "zee-bench-latency") as stack:
        stack.extractor(f"{HAND}={gripper[0]},{gripper[1]}")
        for role in ("commander", "hal"):
            stack.services[role] = stack.add(role, "bench.latency", ["--role", role])
        stack.wait_ready(HAND, 60)
        session = stack.session
        assert session is not None
        time.sleep(0.5)
        sent: dict[str, int] = {}
        floor_sent: dict[int, int] = {}
        with HandClient(session, HAND) as client:
            pinch = next(a for a in client.actions().actions if a.kind == "pinch_tight")
            # Goals and floor samples alternate, so both see the same load (a moving hand, streaming HAL).
            for i in range(args.goals):
                closure = 30.0 + 40.0 * (i % 2)
                start = time.monotonic_ns()
                goal_id = client.send(GraspGoal(pinch.name, pinch.elements, closure=closure))
                sent[goal_id] = start
                time.sleep(0.002)
                floor_sent[i] = time.monotonic_ns()
                list(session.get(FLOOR_QUERY, payload=str(i).encode(), timeout=2))
                time.sleep(0.002)
            time.sleep(0.3)
        reply = next(iter(session.get(TIMES, timeout=5)))
        times = json.loads(reply.ok.payload.to_bytes())
    goal_us = [(times["goals"][g] - t) / 1e3 for g, t in sent.items() if g in times["goals"]]
    floor_us = [(times["floor"][str(i)] - t) / 1e3 for i, t in floor_sent.items() if str(i) in times["floor"]]
    g50, g99 = percentiles(goal_us)
    f50, f99 = percentiles(floor_us)
    print(f"goal→first set-point: p50 {g50:.0f} µs, p99 {g99:.0f} µs over {len(goal_us)} goals; "
          f"floor (bare query + put): p50 {f50:.0f} µs, p99 {f99:.0f} µs over {len(floor_us)}", file=sys.stderr)
    print(json.dumps({
        "goal_to_setpoint_p50_us": round(g50, 1), "goal_to_setpoint_p99_us": round(g99, 1),
        "floor_p50_us": round(f50, 1), "floor_p99_us": round(f99, 1), "ratio_p50": round(g50 / f50, 2),
        "goals": len(goal_us), "goals_lost": args.goals - len(goal_us), "floor_samples": len(floor_us),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
