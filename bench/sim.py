"""hal_mujoco benchmark: physics step time and real-time factor per hand, and the HAL loop's jitter at 500 Hz with
the physics running, against the same-run floor of the same loop with no physics.

Hands: the bundled ones, HERI II and the qb SoftHand (from the corpus), each on a table with one object (a 30 mm
sphere) and closing every actuator towards its closed bound, so contacts and couplings are being solved.

1. Step time: ``SimHand.step`` one 1 ms step at a time, unpaced, for ``--steps`` steps; p50/p99 per step.
   ``rtf`` = simulated time / wall time of that run: the fastest real-time factor the hand can sustain at 1 kHz.
2. Loop jitter: ``MujocoHal`` on ``HalRunner`` (a real Zenoh session on loopback) at 500 Hz, two physics steps
   per cycle, for ``--seconds``; jitter = |period − 2 ms| from ``HalRunner.stats()``, and the paced real-time
   factor the HAL measures itself. The floor: the same runner with a HAL whose move() does nothing. Both loops
   run under ``SCHED_FIFO`` (``--rt-priority``, as ``zee hal-mujoco --rt-priority`` runs on a busy machine; 0
   turns it off; without root they run at normal priority, and ``rt_priority`` in the output is 0).

Each part runs in this process, one after another. Last line of output: one JSON object with ``rtf_min``,
``step_us_p99_max``, ``loop_p99_jitter_us`` (the worst hand), per-hand figures and how loaded the machine was.
Usage: python bench/sim.py [--steps N] [--seconds S] [--rt-priority N]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._load import MachineLoad  # noqa: E402
from schemas.sim import Pose, Scene, SceneObject, Shape, Table  # noqa: E402
from services.hal_mujoco.service import MujocoHal  # noqa: E402
from zee import bus  # noqa: E402
from zee.hal import Hal, HalRunner, JointLimit, Reference, Sensed  # noqa: E402
from zee.hands import bundled  # noqa: E402
from zee.model.hand import HandModel  # noqa: E402
from zee.physics.sim import SimHand  # noqa: E402
from zee.realtime import realtime_refused, rt_priority  # noqa: E402

CORPUS = Path(os.environ.get("ZEE_HANDS", ROOT.parent / "shared" / "hands"))
RATE_HZ = 500.0


def hands() -> dict[str, tuple[Path, Path]]:
    found = dict(bundled())
    for name in ("heri_II", "qbhand"):
        if (CORPUS / name / f"{name}.urdf").is_file():
            found[name] = (CORPUS / name / f"{name}.urdf", CORPUS / name / f"{name}.srdf")
        else:
            print(f"skipping {name}: not found in {CORPUS}", file=sys.stderr)
    return found


def scene() -> Scene:
    """The hand 0.3 m above a table, a sphere on the table below it."""
    sphere = SceneObject("ball", Shape.SPHERE, [0.015], pose=Pose(position=[0.1, 0.1, 0.015]), mass=0.05)
    return Scene(base=Pose(position=[0.0, 0.0, 0.3]), table=Table(), objects=[sphere])


def step_times(model: HandModel, steps: int) -> tuple[np.ndarray, float]:
    sim = SimHand(model, scene())
    sim.set_reference(model.closed_q)
    times = np.empty(steps)
    start = time.perf_counter()
    for k in range(steps):
        t0 = time.perf_counter_ns()
        sim.step(sim.timestep)
        times[k] = time.perf_counter_ns() - t0
    wall = time.perf_counter() - start
    return times / 1e3, steps * sim.timestep / wall


class Idle(Hal):
    """The floor: the same loop, sense() and move() doing nothing."""

    kind = "idle"

    def sense(self) -> Sensed:
        return Sensed([0.0])

    def move(self, ref: Reference) -> None:
        pass


def loop_jitter(hal: Hal, seconds: float, priority: int) -> tuple[float, int]:
    config = bus.peer_config([bus.loopback(bus.free_port())])
    with HalRunner(hal, config=config, rt_priority=priority) as runner:
        time.sleep(seconds)
        stats = runner.stats()
    return stats.jitter_p99_us, stats.overruns


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rt-priority", type=rt_priority, default=10,
                        help="SCHED_FIFO priority of both HAL loops, the floor's too; 0: normal scheduling "
                        "(default 10)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    load = MachineLoad()
    why_not = realtime_refused(args.rt_priority)
    if why_not:
        print(f"loops at normal priority: SCHED_FIFO {why_not}", file=sys.stderr)
    floor, floor_overruns = loop_jitter(Idle("idle", [JointLimit("j", 0.0, 1.0)], rate_hz=RATE_HZ), args.seconds,
                                        args.rt_priority)
    print(f"floor (no physics): loop p99 jitter {floor:.0f} us, {floor_overruns} overruns", file=sys.stderr)
    per_hand: dict[str, dict[str, Any]] = {}
    for name, (urdf, srdf) in hands().items():
        model = HandModel(urdf, srdf)
        times, rtf = step_times(model, args.steps)
        hal = MujocoHal(name, model, scene(), rate_hz=RATE_HZ)
        hal.sim.set_reference(model.closed_q)
        jitter, overruns = loop_jitter(hal, args.seconds, args.rt_priority)
        figures = {"step_us_p50": float(np.percentile(times, 50)), "step_us_p99": float(np.percentile(times, 99)),
                   "rtf": rtf, "paced_rtf": hal.real_time_factor(), "loop_p99_jitter_us": jitter,
                   "loop_overruns": overruns}
        per_hand[name] = {k: round(v, 3) if isinstance(v, float) else v for k, v in figures.items()}
        print(f"{name}: step p50 {figures['step_us_p50']:.0f} us, p99 {figures['step_us_p99']:.0f} us, "
              f"unpaced RTF {rtf:.1f}, paced RTF {figures['paced_rtf']:.3f}, loop p99 jitter {jitter:.0f} us, "
              f"{overruns} overruns", file=sys.stderr)
    summary = {
        "rtf_min": round(min(h["rtf"] for h in per_hand.values()), 3),
        "paced_rtf_min": round(min(h["paced_rtf"] for h in per_hand.values()), 3),
        "step_us_p99_max": round(max(h["step_us_p99"] for h in per_hand.values()), 1),
        "loop_p99_jitter_us": round(max(h["loop_p99_jitter_us"] for h in per_hand.values()), 1),
        "loop_p99_jitter_us_floor": round(floor, 1),
        "physics_hz": 1000,
        "loop_hz": RATE_HZ,
        "rt_priority": 0 if why_not else args.rt_priority,  # the loops' SCHED_FIFO priority as run (0: normal)
        "hands": per_hand,
        **load.report(),
    }
    print(load.describe(), file=sys.stderr)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
