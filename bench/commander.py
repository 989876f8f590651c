"""Commander per-tick cost: µs per hand per tick of its control step, in-process (no Zenoh), for N hands.

Measured in CPU time of the benchmark's thread, so the figures hold on a machine shared with other work
(the time this process waits for a core is not counted; its caches shared with the others still are).

One tick is what the commander's control loop does for its hands between reading and sending: decode each
hand's state (the service's validating decoder), take it (``observe``), step every hand (the service's
`Stepper`) and encode each set-point. Every hand runs a slow goal, so all of them stream live trajectories,
and a "HAL" that follows its set-points exactly produces the next states (outside the timed part).

Baselines in the same run: ``floor`` — decode the state, build and encode a fixed set-point, per hand (the
floor of bench/fleet.py without Zenoh: no commander can do less); ``one_by_one`` — the same hands each
stepped on its own (``HandController.step``), as the commander did before hands were stepped together.
Each figure is the median over rounds that alternate the three, so a load spike hits all of them alike.

Last line: one JSON object with, per model and N, ``stepped_us``, ``one_by_one_us`` and ``floor_us`` (µs per
hand per tick), ``stepped_vs_floor``, and how loaded the machine was.
Usage: python bench/commander.py [--hands 1,16,64] [--ticks 500] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._load import MachineLoad  # noqa: E402
from schemas import ActionCatalog, HandInfo  # noqa: E402
from schemas.messages import GraspGoal, HandState, JointSetpoint  # noqa: E402
from services.commander.core import HandController, Stepper  # noqa: E402
from zee.bus import MSGPACK_ENCODER, msgpack_decoder  # noqa: E402
from zee.extraction.extract import extract  # noqa: E402
from zee.hands import bundled  # noqa: E402
from zee.model.hand import HandModel  # noqa: E402

MODELS = ("parallel_gripper", "five_finger")  # 1 and 13 actuated joints
PERIOD_S = 0.002  # 500 Hz


class Fleet:
    """N hands of one model, each with a slow goal, and a HAL side that follows their set-points."""

    def __init__(self, info: HandInfo, catalog: ActionCatalog, n: int) -> None:
        self.decoder = msgpack_decoder(HandState)
        self.controllers = [HandController(info, catalog) for _ in range(n)]
        self.names = list(self.controllers[0].names)
        self.positions = [[float(p) for p in c.open] for c in self.controllers]
        # The action that moves most joints: the widest rows.
        action = max(catalog.actions, key=lambda a: len(getattr(a, "targets", ())))
        self.goals = [GraspGoal(action.name, list(action.elements), closure=c, max_velocity=0.05) for c in (100.0, 0.0)]
        self.heading = [0] * n  # the goal each hand runs
        self.now = 0.0
        self.payloads = self._states()
        for c, payload in zip(self.controllers, self.payloads, strict=True):
            c.observe(self.decoder.decode(payload), self.now)
            c.start(self.goals[0], self.now)

    def _states(self) -> list[bytes]:
        return [MSGPACK_ENCODER.encode(HandState("h", 0, 0, self.names, p, [0.0] * len(p), [0.0] * len(p)))
                for p in self.positions]

    def run(self, ticks: int, tick: Callable[[], list[JointSetpoint | None]]) -> float:
        """µs per hand per tick of ``tick`` over ``ticks`` ticks."""
        spent = 0.0
        for _ in range(ticks):
            self.now += PERIOD_S
            start = time.thread_time()  # CPU time: a bench on a shared machine is not charged for others' turns
            setpoints = tick()
            spent += time.thread_time() - start
            for k, setpoint in enumerate(setpoints):  # the HAL follows; a goal that ended is sent again, reversed
                if setpoint is not None:
                    self.positions[k] = setpoint.position
                if self.controllers[k].goal is None:
                    self.heading[k] ^= 1
                    self.controllers[k].start(self.goals[self.heading[k]], self.now)
            self.payloads = self._states()
        return spent / ticks / len(self.controllers) * 1e6

    def take_states(self) -> None:
        for c, payload in zip(self.controllers, self.payloads, strict=True):
            c.observe(self.decoder.decode(payload), self.now)

    def stepped(self, stepper: Stepper) -> list[JointSetpoint | None]:
        self.take_states()
        ticks = stepper.step(self.controllers, self.now)
        setpoints = [t.setpoint if not isinstance(t, Exception) else None for t in ticks]
        for setpoint in setpoints:
            MSGPACK_ENCODER.encode(setpoint)
        return setpoints

    def one_by_one(self) -> list[JointSetpoint | None]:
        self.take_states()
        setpoints = [c.step(self.now).setpoint for c in self.controllers]
        for setpoint in setpoints:
            MSGPACK_ENCODER.encode(setpoint)
        return setpoints

    def floor(self) -> list[JointSetpoint | None]:
        for payload in self.payloads:
            self.decoder.decode(payload)
            MSGPACK_ENCODER.encode(JointSetpoint("h", 1, time.time_ns(), self.names, [0.0] * len(self.names)))
        return [None] * len(self.controllers)


def measure(info: HandInfo, catalog: ActionCatalog, n: int, ticks: int, rounds: int) -> dict[str, Any]:
    fleet = Fleet(info, catalog, n)
    stepper = Stepper()
    figures: dict[str, list[float]] = {"stepped_us": [], "one_by_one_us": [], "floor_us": []}
    fleet.run(ticks // 5, lambda: fleet.stepped(stepper))  # warm up
    for _ in range(rounds):
        figures["floor_us"].append(fleet.run(ticks, fleet.floor))
        figures["stepped_us"].append(fleet.run(ticks, lambda: fleet.stepped(stepper)))
        figures["one_by_one_us"].append(fleet.run(ticks, fleet.one_by_one))
    row: dict[str, Any] = {k: round(statistics.median(v), 2) for k, v in figures.items()}
    row["stepped_vs_floor"] = round(row["stepped_us"] / row["floor_us"], 2)
    moving = sum(c.goal is not None for c in fleet.controllers)
    row["moving"] = moving  # hands with a running goal at the end: all of them, or the figures are not of motion
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hands", default="1,16,64", help="the N to measure (default 1,16,64)")
    parser.add_argument("--ticks", type=int, default=500, help="ticks per round and figure (default 500)")
    parser.add_argument("--rounds", type=int, default=5, help="rounds; each figure is their median (default 5)")
    args = parser.parse_args()
    load = MachineLoad()
    results: dict[str, dict[str, Any]] = {}
    for name in MODELS:
        model = HandModel(*bundled()[name])
        info, catalog = model.info("h"), extract(model, "h").catalog
        results[name] = {}
        for n in (int(v) for v in args.hands.split(",")):
            row = results[name][str(n)] = measure(info, catalog, n, args.ticks, args.rounds)
            print(f"{name:16s} {n:4d} hands ({len(info.actuated):2d} joints): stepped {row['stepped_us']:6.2f}, one by "
                  f"one {row['one_by_one_us']:6.2f}, floor {row['floor_us']:5.2f} µs/hand/tick "
                  f"(x{row['stepped_vs_floor']} the floor)", file=sys.stderr)
    print(load.describe() + " (figures on a busy machine are indicative only)", file=sys.stderr)
    print(json.dumps({"models": results, **load.report()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
