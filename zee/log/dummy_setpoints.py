"""The fallback of ``zee replay --against-dummy`` for logs without goal requests: the recorded set-points
re-run on a dummy HAL, its measured positions compared with the recorded hand's."""


from __future__ import annotations

import bisect
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from schemas.messages import HandState, JointSetpoint
from zee import bus
from zee.log.files import LogError, log_files
from zee.log.goals import (
    RecordedGoal,
    recorded_goals,
    recorded_setpoints,
)
from zee.log.reader import decode, iter_log
from zee.log.replay import replay


@dataclass
class DummyComparison:
    """One recorded goal against the dummy HAL driven by the same set-points."""

    goal_id: str
    recorded_status: str | None
    errors: dict[str, float]  # recorded minus dummy measured position at the goal's end, per joint

    @property
    def max_error(self) -> float | None:
        return max((abs(e) for e in self.errors.values()), default=None)


@dataclass
class DummyReplay:
    setpoints: int  # recorded set-points sent to the dummy
    states: int  # dummy states received meanwhile
    goals: list[DummyComparison]
    tracking_rms: dict[str, float]  # RMS of recorded minus dummy measured position over the run, per joint
    mode: str = "setpoints"

    def within(self, tolerance: float) -> bool:
        """Every goal compared, at its end, within ``tolerance`` of the recorded hand (and at least one)."""
        errors = [g.max_error for g in self.goals if g.max_error is not None]
        return bool(errors) and all(e <= tolerance for e in errors)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def dummy_source(description: str, hand: str) -> str:
    """``HAND=URDF,SRDF`` for the dummy, named as the recorded hand (a bundled name is expanded)."""
    from zee.hands import bundled

    if "=" not in description:
        hands = bundled()
        if description not in hands:
            raise LogError(f"'{description}' is not a bundled hand ({', '.join(hands)}); use URDF,SRDF")
        urdf, srdf = hands[description]
        return f"{hand}={urdf},{srdf}"
    name = description.partition("=")[0]
    if name != hand:
        raise LogError(f"the dummy must run as the recorded hand '{hand}', not '{name}'")
    return description


def _at(times: Sequence[int], values: Sequence[dict[str, float]], t: int) -> dict[str, float] | None:
    """The last value at or before ``t`` (times sorted)."""

    i = bisect.bisect_right(times, t) - 1
    return values[i] if i >= 0 else None


def replay_setpoints_against_dummy(
    paths: Iterable[str | Path],
    hand: str,
    description: str,
    *,
    speed: float = 1.0,
    port: int | None = None,
    obstacle: str | None = None,
    settle_s: float = 0.5,
    timeout_s: float = 60.0,
    recorded: Sequence[RecordedGoal] | None = None,
) -> DummyReplay:
    """Drive a dummy HAL of ``hand`` with the recorded set-points and compare it with the recorded hand.

    The fallback of ``zee replay --against-dummy`` for logs without goal requests. ``description`` is
    a bundled hand name or ``URDF,SRDF`` files as ``HAND=URDF,SRDF`` (the dummy is started as
    ``hand``, the recorded id). The dummy runs in its own loopback mesh on ``port`` (free by default)
    through :class:`zee.stack.Stack`; set-points go out with the recorded pacing divided by ``speed``.
    Compared: the measured positions at the end of every recorded goal, and the RMS of the
    difference over the whole run. The commander is not re-run: this checks the hand (simulation vs
    reality) under the same references.
    """
    from zee.stack import Stack

    files = log_files(paths)
    space = bus.KeySpace()
    keys = space.hand(hand)
    setpoints = recorded_setpoints(files, hand, space=space)
    if not setpoints:
        raise LogError(f"no set-points of hand {hand!r} in {', '.join(map(str, files))}")
    rec_t: list[int] = []
    rec_q: list[dict[str, float]] = []
    for m in iter_log(files, topics={keys.state}):
        st = decode(m)
        rec_t.append(m.log_time)
        rec_q.append(dict(zip(st.names, st.position, strict=True)))
    goals = list(recorded) if recorded is not None else recorded_goals(files, hand, space=space)
    source = dummy_source(description, hand)

    echoed: list[int] = []  # arrival (monotonic ns) of our own set-points: anchors replay time to log time
    dummy: list[tuple[int, dict[str, float]]] = []
    with Stack(port or bus.free_port()) as stack:
        stack.hal_dummy(source, obstacle=obstacle)
        try:
            stack.wait_ready(hand, timeout=timeout_s, services=("hal",))
        except (TimeoutError, RuntimeError) as e:
            raise LogError(f"the dummy HAL for {hand} did not come up: {e}") from None
        session = stack.session
        assert session is not None
        subs: list[bus.TypedSubscriber[Any]] = [
            bus.TypedSubscriber(session, keys.state, HandState, lambda st, _s: dummy.append(
                (time.monotonic_ns(), dict(zip(st.names, st.position, strict=True))))),
            bus.TypedSubscriber(session, keys.setpoint, JointSetpoint, lambda _sp, _s: echoed.append(
                time.monotonic_ns())),
        ]
        try:
            replay(session, files, speed=speed, keys=[keys.setpoint])
            time.sleep(settle_s)
        finally:
            for sub in subs:
                sub.close()
    if not echoed or not dummy:
        raise LogError("the dummy HAL published nothing while the set-points were replayed")
    anchor_log, anchor_wall = setpoints[0][0], echoed[0]
    scale = speed if 0 < speed < math.inf else 1.0
    dummy_t = [anchor_log + int((t - anchor_wall) * scale) for t, _ in dummy]
    dummy_q = [q for _, q in dummy]

    comparisons: list[DummyComparison] = []
    for g in goals:
        end = g.result_ns or g.end_ns
        a, b = _at(rec_t, rec_q, end), _at(dummy_t, dummy_q, end)
        errors = {j: a[j] - b[j] for j in a.keys() & b.keys()} if a and b else {}
        comparisons.append(DummyComparison(g.goal_id, g.status, dict(sorted(errors.items()))))
    sums: dict[str, float] = {}
    n = 0
    last = setpoints[-1][0]
    for t, q in zip(rec_t, rec_q, strict=True):
        if not anchor_log <= t <= last:
            continue
        other = _at(dummy_t, dummy_q, t)
        if other is None:
            continue
        n += 1
        for j in q.keys() & other.keys():
            sums[j] = sums.get(j, 0.0) + (q[j] - other[j]) ** 2
    rms = {j: math.sqrt(v / n) for j, v in sorted(sums.items())} if n else {}
    return DummyReplay(len(setpoints), len(dummy), comparisons, rms)
