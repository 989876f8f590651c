"""Goals as seen on the bus (request, set-points, feedback, result), and comparing two runs of them."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from schemas.messages import GoalFeedback, GoalResult, GraspGoal, JointSetpoint
from zee import bus
from zee.log.reader import decode, iter_log

DEFAULT_TOLERANCE = 0.02  # rad (or m): a replayed goal's final positions this close to the recorded ones match


_GOAL_MESSAGES = frozenset({"GraspGoal", "JointSetpoint", "GoalFeedback", "GoalResult"})


@dataclass
class RecordedGoal:
    """One grasp goal as seen on the bus: its request, set-points, feedback and result.

    ``request`` is the :class:`GraspGoal` the commander published on ``goal/<id>/request`` when it
    accepted the goal; None in logs recorded before requests were published, and for a goal accepted
    before the recording started.
    """

    hand: str
    goal_id: str
    first_ns: int  # first request, set-point or feedback of the goal (log time)
    last_setpoint_ns: int | None = None
    result_ns: int | None = None
    setpoints: int = 0
    targets: dict[str, float] = field(default_factory=dict)  # last reference of every joint it drove
    progress: float | None = None
    phases: list[tuple[int, str]] = field(default_factory=list)  # (log time, phase) at each change
    result: GoalResult | None = None
    request: GraspGoal | None = None
    request_ns: int | None = None  # log time of the request

    @property
    def status(self) -> str | None:
        return self.result.status.value if self.result else None

    @property
    def end_ns(self) -> int:
        times = (self.first_ns, self.request_ns, self.last_setpoint_ns, self.result_ns)
        return max(t for t in times if t is not None)


def hand_topics(space: bus.KeySpace, hand: str | None) -> Callable[[str], bool]:
    def wanted(topic: str) -> bool:
        parts = space.split(topic)
        return parts is not None and (hand is None or parts[0] == hand)

    return wanted


def recorded_goals(
    paths: Iterable[str | Path], hand: str | None = None, *, space: bus.KeySpace | None = None
) -> list[RecordedGoal]:
    """Every goal of ``hand`` (or of every hand), in order of first appearance."""
    space = space or bus.KeySpace()
    goals: dict[tuple[str, str], RecordedGoal] = {}
    for m in iter_log(paths, topics=hand_topics(space, hand)):
        if m.garbage or m.type_name not in _GOAL_MESSAGES:
            continue
        parts = space.split(m.topic)
        assert parts is not None
        msg = decode(m)
        if isinstance(msg, GraspGoal):
            goal_id: str | None = parts[1].split("/")[1]  # goal/<id>/request: the id is in the key only
        else:
            goal_id = msg.goal_id
        if goal_id is None:
            continue  # a reference not tied to a goal (a hold, a manual jog)
        goal = goals.get((parts[0], goal_id))
        if goal is None:
            goal = goals[(parts[0], goal_id)] = RecordedGoal(parts[0], goal_id, m.log_time)
        if isinstance(msg, GraspGoal):
            if goal.request is None:
                goal.request, goal.request_ns = msg, m.log_time
        elif isinstance(msg, JointSetpoint):
            goal.setpoints += 1
            goal.last_setpoint_ns = m.log_time
            goal.targets.update(zip(msg.names, msg.position, strict=True))
        elif isinstance(msg, GoalFeedback):
            goal.progress = msg.progress
            if msg.phase is not None and (not goal.phases or goal.phases[-1][1] != msg.phase):
                goal.phases.append((m.log_time, msg.phase))
        else:
            goal.result, goal.result_ns = msg, m.log_time
    return list(goals.values())


def recorded_setpoints(
    paths: Iterable[str | Path], hand: str, *, space: bus.KeySpace | None = None
) -> list[tuple[int, JointSetpoint]]:
    """``(log time, set-point)`` of ``hand`` in recorded order: the input to re-run against a HAL."""
    space = space or bus.KeySpace()
    topic = space.hand(hand).setpoint
    return [(m.log_time, decode(m)) for m in iter_log(paths, topics={topic})]


@dataclass
class GoalComparison:
    """A recorded goal against its replay: the status, and the final positions (``GoalResult.positions``)."""

    goal_id: str
    recorded_status: str | None
    replayed_status: str | None
    max_position_error: float | None  # max |recorded - replayed| over joints in both results
    replayed_goal_id: str | None = None
    missing_joints: list[str] = field(default_factory=list)  # in the positions of one result only
    tolerance: float = DEFAULT_TOLERANCE
    compared: bool = True  # False when the recording has nothing to compare with (no result recorded)
    offset_s: float | None = None  # recorded request time after the first request
    spacing_error_ms: float | None = None  # replayed minus recorded time since the previous request
    note: str = ""

    @property
    def same(self) -> bool:
        return self.recorded_status == self.replayed_status

    @property
    def positions_match(self) -> bool:
        error = self.max_position_error
        return not self.missing_joints and (error is None or error <= self.tolerance)

    @property
    def matches(self) -> bool:
        return self.same and self.positions_match

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "same": self.same, "positions_match": self.positions_match, "matches": self.matches}


def position_difference(a: GoalResult | None, b: GoalResult | None) -> tuple[float | None, list[str]]:
    """Max |a - b| over the joints of both results, and the joints only one of them has."""
    if a is None or b is None:
        return None, []
    common = a.positions.keys() & b.positions.keys()
    missing = sorted(a.positions.keys() ^ b.positions.keys())
    err = max((abs(a.positions[j] - b.positions[j]) for j in common), default=None)
    return err, missing


def compare_goals(recorded: Sequence[RecordedGoal], replayed: Sequence[RecordedGoal], *,
                  tolerance: float = DEFAULT_TOLERANCE) -> list[GoalComparison]:
    """Pair goals in order (ids differ between runs) and compare outcomes and final positions."""
    out: list[GoalComparison] = []
    for a, b in zip(recorded, replayed, strict=False):
        err, missing = position_difference(a.result, b.result)
        out.append(GoalComparison(a.goal_id, a.status, b.status, err, b.goal_id, missing, tolerance,
                                  compared=a.result is not None))
    return out
