"""hal_dummy's simulation on real Pinocchio/coal models: contact blocks the actuators that push into it."""

from __future__ import annotations

import numpy as np

from services.hal_dummy.sim import DummyHand, VirtualObject
from zee.hands import bundled
from zee.model.hand import HandModel

DT = 0.002


def test_holding_an_object_blocks_without_new_collision_queries() -> None:
    hand = HandModel(*bundled()["parallel_gripper"])
    sim = DummyHand(hand, VirtualObject.parse("sphere,0.02,0,0,0.1"))  # between the pads
    closed = hand.upper.copy() if abs(hand.upper[0]) > abs(hand.lower[0]) else hand.lower.copy()
    for _ in range(5000):  # close on the sphere until the drive stalls
        sim.step(closed, DT)
        if sim.stalled:
            break
    assert sim.stalled == [hand.actuated[0]] and not np.allclose(sim.q, closed)
    held, effort = sim.q.copy(), sim.effort.copy()

    queries = 0
    count = sim._collisions

    def counted(q: np.ndarray) -> set[int]:
        nonlocal queries
        queries += 1
        return count(q)

    sim._collisions = counted  # type: ignore[method-assign]
    for _ in range(20):  # still pushing the same way: the same outcome, for free
        sim.step(closed, DT)
        assert sim.stalled == [hand.actuated[0]]
        assert np.array_equal(sim.q, held) and np.array_equal(sim.effort, effort) and not np.any(sim.velocity)
    assert queries == 0
    sim.step(hand.open_q, DT)  # letting go moves again, checked as any move
    assert not sim.stalled and not np.array_equal(sim.q, held) and queries > 0
