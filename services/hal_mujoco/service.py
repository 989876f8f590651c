"""hal_mujoco: a hand in MuJoCo physics, in a scene with objects, served as a HAL on Zenoh.

``move()`` advances the physics by ``speed / rate`` seconds in 1 ms steps, so the HAL loop paces it: at
``--speed 1`` simulated time follows the wall clock (real-time factor and overruns reported), a larger speed
runs faster than real time on the simulated clock. Besides the HAL keys it serves ``<hand>/sim/status``,
``<hand>/sim/base`` (move the base) and ``<hand>/sim/snapshot`` (an offscreen PNG).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from schemas.messages import ErrorCode
from schemas.sim import BaseMove, Scene, SimStatus, Snapshot, SnapshotRequest, StatusRequest
from zee import bus
from zee.cliargs import add_service_arguments, positive
from zee.errors import ZeeError
from zee.hal import DEFAULT_RATE_HZ, Hal, JointLimit, Reference, Sensed, add_loop_arguments, serve_from_args
from zee.model.hand import HandModel
from zee.model.handinput import HandOptions
from zee.physics.picture import png_bytes, render, write_picture
from zee.physics.scene import hand_in_scene
from zee.physics.sim import SimHand, real_time_factor

log = logging.getLogger("zee.hal_mujoco")

RTF_WINDOW = 500  # HAL cycles over which the real-time factor is measured (1 s at 500 Hz)


def sim_key(keys: bus.HandKeys, name: str) -> str:
    return keys.sim(name)


class MujocoHal(Hal):
    kind = "mujoco"

    def __init__(self, hand: str, model: HandModel, scene: Scene, scene_file: Path | None = None, *,
                 rate_hz: float = DEFAULT_RATE_HZ, speed: float = 1.0, self_collision: str = "tips") -> None:
        joints = [JointLimit(n, model.joint[n].lower, model.joint[n].upper, model.joint[n].velocity,
                             model.joint[n].effort) for n in model.actuated]
        super().__init__(hand, joints, rate_hz=rate_hz)
        self.sim = SimHand(model, scene, scene_file, self_collision=self_collision)
        self.speed = speed
        self.overruns = 0
        self._lock = threading.Lock()  # the loop steps the physics; queries read it
        self._clock: deque[tuple[float, float]] = deque(maxlen=RTF_WINDOW)  # (wall, sim) per cycle
        self._pending_lifts = sorted(scene.lifts, key=lambda lift: lift.at_s)

    def sense(self) -> Sensed:
        with self._lock:
            q, v, e = self.sim.joint_state()
            stalled, blocked_by = self.sim.stalled(q, v)
            return Sensed(q.tolist(), v.tolist(), e.tolist(), stalled=stalled, blocked_by=blocked_by,
                          extra=self.sim.other_joints(), contact_force=self.sim.tip_forces())

    def move(self, ref: Reference) -> None:
        with self._lock:
            self.sim.set_reference(ref.position, ref.max_effort)
            while self._pending_lifts and self.sim.time >= self._pending_lifts[0].at_s:
                lift = self._pending_lifts.pop(0)
                self.sim.move_base(lift.offset, lift.duration_s)
            self.sim.step(self.speed / self.rate_hz)
            now = time.monotonic()
            if self._clock and now - self._clock[-1][0] > 2.0 / self.rate_hz:
                self.overruns += 1  # the loop came late: simulated time fell behind the wall clock
            self._clock.append((now, self.sim.time))

    def real_time_factor(self) -> float:
        with self._lock:
            if len(self._clock) < 2:
                return 0.0
            (w0, s0), (w1, s1) = self._clock[0], self._clock[-1]
        return real_time_factor(s1 - s0, w1 - w0)

    # ------------------------------------------------------------------------------------- sim queries

    def status(self) -> SimStatus:
        rtf = self.real_time_factor()
        with self._lock:
            motion = self.sim.last_motion
            return SimStatus(
                hand=self.hand, sim_time_s=self.sim.time, timestep_s=self.sim.timestep, speed=self.speed,
                real_time_factor=rtf, overruns=self.overruns, base_position=self.sim.base_position().tolist(),
                base_moving=self.sim.motion is not None,
                base_moved=float(np.linalg.norm(motion.offset)) if motion is not None else 0.0,
                objects=self.sim.objects(), tip_force=self.sim.tip_forces(),
                coupling_error_max=self.sim.coupling_error(),
            )

    def move_base(self, request: BaseMove) -> SimStatus:
        with self._lock:
            if self.sim.motion is not None:
                raise bus.RpcError(ErrorCode.BAD_REQUEST, "the base is still moving")
            self.sim.move_base(request.offset, request.duration_s)
        return self.status()

    def snapshot(self, request: SnapshotRequest) -> Snapshot:
        with self._lock:  # render a copy: the loop keeps stepping meanwhile
            data = self.sim.copy_data()
        try:
            image = render(self.sim.model, data, request.width, request.height)
        except Exception as exc:  # no GL: EGL/OSMesa missing
            raise bus.RpcError(ErrorCode.INTERNAL, f"offscreen rendering unavailable: {exc}") from None
        return Snapshot(request.width, request.height, png_bytes(image))

    def declare(self, session: zenoh.Session, keys: bus.HandKeys) -> list[Any]:
        return [
            bus.declare_rpc(session, sim_key(keys, "status"), StatusRequest, lambda _r, _q: self.status()),
            bus.declare_rpc(session, sim_key(keys, "base"), BaseMove, lambda r, _q: self.move_base(r)),
            bus.declare_rpc(session, sim_key(keys, "snapshot"), SnapshotRequest, lambda r, _q: self.snapshot(r)),
        ]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zee-hal-mujoco",
        description="Simulate a hand in MuJoCo physics (optionally in a scene with a table and objects) and "
        "serve it as a HAL on Zenoh.",
    )
    parser.add_argument("hand", metavar="HAND", help="a bundled hand name, or HAND=URDF,SRDF")
    parser.add_argument("--scene", metavar="FILE", help="scene file (YAML/JSON) or a shipped scene's name")
    parser.add_argument("--rate", type=positive, default=DEFAULT_RATE_HZ, help="HAL loop rate in Hz (default 500)")
    parser.add_argument("--speed", type=positive, default=1.0,
                        help="simulated seconds per wall-clock second (default 1: real time; larger runs faster "
                        "on the simulated clock)")
    parser.add_argument("--render", metavar="PNG", help="do not serve: write an offscreen picture of the scene "
                        "(hand open, after 0.5 s of physics) to this file and exit")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"),
                        help="picture size for --render (default 640 480)")
    parser.add_argument("--self-collision", choices=["tips", "all"], default="tips",
                        help="hand-hand contacts: between fingertips only (default, as hal_dummy) or every link pair")
    HandOptions.add_arguments(parser)
    add_loop_arguments(parser)
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s hal_mujoco %(levelname)s %(message)s")
    try:
        hand, model, scene, path = hand_in_scene(args.hand, args.scene, HandOptions.from_args(args))
        hal = MujocoHal(hand, model, scene, path, rate_hz=args.rate, speed=args.speed,
                        self_collision=args.self_collision)
    except (ZeeError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    sim = hal.sim
    if args.render:
        return write_picture(sim, Path(args.render), *args.size)
    import mujoco  # here, after zee.physics has set MUJOCO_GL (offscreen rendering without a display)

    log.info("MuJoCo %s: %s, %d bodies, %d explicit hand contact pairs, %.0f Hz physics, speed %g",
             mujoco.__version__, model.name, sim.model.nbody, sim.model.npair, 1 / sim.timestep, args.speed)
    for fit in sim.fits:
        if not fit.exact:
            log.info("coupling %s <- %s fitted by a quartic: max error %.4f over the leader's range",
                     fit.follower, fit.leader, fit.error)
    code = serve_from_args(hal, args)
    log.info("real-time factor %.3f over the last second, %d late cycles", hal.real_time_factor(), hal.overruns)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
