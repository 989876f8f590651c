"""hal_dummy: a simulated hand on the HAL base, for any URDF + SRDF.

`sense()` reads the simulation (mimic followers and passive joints published as extra joints) and
`move()` advances it towards the references by the time since the last move (at most a few periods).
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence

from services.hal_dummy.sim import DummyHand, VirtualObject
from zee.cliargs import add_service_arguments, positive
from zee.errors import ZeeError
from zee.hal import DEFAULT_RATE_HZ, Hal, JointLimit, Reference, Sensed, add_loop_arguments, serve_from_args
from zee.model.hand import HandModel
from zee.model.handinput import HandOptions

log = logging.getLogger("zee.hal_dummy")
MAX_STEP_PERIODS = 5  # one simulation step covers at most this many loop periods


class DummyHal(Hal):
    kind = "dummy"

    def __init__(
        self, hand: str, model: HandModel, obstacle: VirtualObject | None = None, rate_hz: float = DEFAULT_RATE_HZ,
        frozen: Sequence[str] = (),
    ) -> None:
        joints = [JointLimit(n, model.joint[n].lower, model.joint[n].upper, model.joint[n].velocity,
                             model.joint[n].effort) for n in model.actuated]
        super().__init__(hand, joints, rate_hz=rate_hz)
        self.sim = DummyHand(model, obstacle, frozen)
        self._actuated = set(model.actuated)
        self._last_move: float | None = None

    def sense(self) -> Sensed:
        names, position, velocity, effort = self.sim.joint_state()
        extra = {n: (p, v, e) for n, p, v, e in zip(names, position, velocity, effort, strict=True)
                 if n not in self._actuated}
        return Sensed(self.sim.q.tolist(), self.sim.velocity.tolist(), self.sim.effort.tolist(),
                      stalled=self.sim.stalled, blocked_by=self.sim.blocked_by, extra=extra)

    def move(self, ref: Reference) -> None:
        # Simulated time follows the wall clock: a loop slowed down by a loaded host (or by the collision
        # queries of a mesh hand) still moves the hand at its real speed, in longer steps (capped, so that a
        # process stopped for a while does not jump).
        now = time.monotonic()
        period = 1.0 / self.rate_hz
        dt = period if self._last_move is None else min(max(now - self._last_move, 0.0), MAX_STEP_PERIODS * period)
        self._last_move = now
        self.sim.step(ref.position, dt, ref.max_effort)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zee-hal-dummy", description="Simulate a hand from its URDF + SRDF and serve it as a HAL on Zenoh."
    )
    parser.add_argument("hand", metavar="HAND",
                        help="a bundled hand name, or HAND=URDF[,SRDF] (without HAND= the id is the robot name)")
    parser.add_argument("--object", metavar="SPEC", help="virtual object in the hand frame: sphere,R,X,Y,Z or "
                        "box,SX,SY,SZ,X,Y,Z (metres)")
    parser.add_argument("--rate", type=positive, default=DEFAULT_RATE_HZ, help="loop rate in Hz (default 500)")
    HandOptions.add_arguments(parser)
    parser.add_argument("--freeze", action="append", default=[], metavar="JOINT",
                        help="simulate a motor fault: this actuated joint never moves (repeatable)")
    add_loop_arguments(parser)
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    from zee.catalog.source import HandSource

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s hal_dummy %(levelname)s %(message)s")
    try:
        hand_id, model = HandSource.parse(args.hand).load(HandOptions.from_args(args))
        obstacle = VirtualObject.parse(args.object) if args.object else None
        hal = DummyHal(hand_id, model, obstacle, args.rate, args.freeze)
    except (ZeeError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    return serve_from_args(hal, args)


if __name__ == "__main__":
    raise SystemExit(main())
