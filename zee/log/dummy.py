"""``zee replay --against-dummy``: a log's goal requests re-sent to a fresh stack with a simulated hand, and
the results compared (logs without requests: :mod:`zee.log.dummy_setpoints`)."""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from schemas.messages import ErrorCode, GoalResult, GoalStatus, HandState
from zee import bus
from zee.log.dummy_setpoints import DummyReplay, dummy_source, replay_setpoints_against_dummy
from zee.log.files import LogError, log_files
from zee.log.goals import (
    DEFAULT_TOLERANCE,
    GoalComparison,
    RecordedGoal,
    position_difference,
    recorded_goals,
)

if TYPE_CHECKING:
    from zee.client import HandClient

STOP_MOTION_MIN = 1e-3  # rad (or m): a goal stopped after moving less than this is stopped by time, not by position
STOP_WAIT_MAX_S = 3.0  # a preempt or cancel waits at most this long past its recorded time for the position


@dataclass
class GoalReplay:
    """The recorded goal requests of one hand re-sent to a fresh dummy stack, goal by goal."""

    hand: str
    description: str
    tolerance: float
    goals: list[GoalComparison]  # in recorded request order
    skipped: list[str]  # recorded goals without a request (accepted before the recording started): not re-sent
    cancels: int  # cancel requests re-issued (at the recorded result time of cancelled goals)
    max_lag_ms: float  # worst lateness of a request or cancel against its recorded spacing (waits included)
    mode: str = "goals"

    @property
    def compared(self) -> list[GoalComparison]:
        return [c for c in self.goals if c.compared]

    @property
    def ok(self) -> bool:
        """Every goal with a recorded result reproduced (and at least one had one)."""
        return bool(self.compared) and all(c.matches for c in self.compared)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["goals"] = [c.to_dict() for c in self.goals]
        out["ok"] = self.ok
        return out


def replay_against_dummy(
    paths: Iterable[str | Path],
    hand: str,
    description: str,
    *,
    speed: float = 1.0,
    port: int | None = None,
    obstacle: str | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    timeout_s: float = 60.0,
) -> GoalReplay | DummyReplay:
    """``zee replay --against-dummy``: :func:`replay_goals_against_dummy` when the log holds goal
    requests of ``hand``, else (a log recorded before the commander published them)
    :func:`replay_setpoints_against_dummy`. ``speed`` paces the set-point mode only: goals replay in
    real time, since the commander's trajectories and deadlines do.
    """
    files = log_files(paths)
    goals = recorded_goals(files, hand)
    if any(g.request is not None for g in goals):
        return replay_goals_against_dummy(files, hand, description, port=port, obstacle=obstacle,
                                          tolerance=tolerance, timeout_s=timeout_s, recorded=goals)
    return replay_setpoints_against_dummy(files, hand, description, speed=speed, port=port, obstacle=obstacle,
                                          timeout_s=timeout_s, recorded=goals)


def replay_goals_against_dummy(
    paths: Iterable[str | Path],
    hand: str,
    description: str,
    *,
    port: int | None = None,
    obstacle: str | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    timeout_s: float = 60.0,
    grace_s: float = 5.0,
    recorded: Sequence[RecordedGoal] | None = None,
) -> GoalReplay:
    """Re-send the recorded goal requests of ``hand`` to a fresh stack and compare the results.

    The stack is :class:`zee.stack.Stack` on ``port`` (free by default: a private loopback mesh): an
    extractor serving ``description`` (a bundled hand name, or ``HAND=URDF,SRDF``) as ``hand``, a
    commander, and a dummy HAL (with the virtual ``obstacle``). Requests go out in recorded order with
    their recorded spacing (request log times), so a goal preempted in the recording is preempted
    again at the same point of its motion. Order of events beats the clock: a goal that had ended
    (other than preempted) before a later request was recorded must end before that request is
    re-sent (a replayed goal a few ms slower would be preempted instead), and an event that goes out
    late delays the following ones by as much, keeping their spacing. Cancel requests are not on the
    bus: a goal whose recorded result is ``cancelled`` is cancelled at its recorded result time.
    Position beats the clock too: an event that stopped a moving goal (the request that preempted it,
    the cancel) goes out when the replayed goal has moved as far as the recorded one had when it was
    stopped (its recorded result positions, on the joint that moved most; at most
    :data:`STOP_WAIT_MAX_S` past its recorded time), since how far a goal gets in a given time
    depends on how busy the host is; the same log then gets the same verdict run after run.
    Deadlines run in the commander, as they did. Each replayed goal gets until its recorded result
    time plus ``grace_s`` to finish.

    A goal matches when its replayed status equals the recorded one and its final positions
    (``GoalResult.positions``) cover the same joints, each within ``tolerance`` (rad or m). Goals
    without a recorded result are replayed but not compared. The dummy starts from a fresh dummy's
    pose: a log that did not (a real hand left half-closed) can differ on goals that stop short of
    their target (preempted, cancelled, deadline).
    """
    from zee.client import HandClient
    from zee.stack import Stack

    files = log_files(paths)
    space = bus.KeySpace()
    goals = list(recorded) if recorded is not None else recorded_goals(files, hand, space=space)
    requested = sorted((g for g in goals if g.request is not None and g.request_ns is not None),
                       key=lambda g: g.request_ns or 0)
    if not requested:
        raise LogError(f"no goal requests of hand {hand!r} in {', '.join(map(str, files))}")
    skipped = [g.goal_id for g in goals if g.request is None]
    source = dummy_source(description, hand)
    schedule = _Schedule.of(requested)
    arrivals: dict[str, int] = {}  # replayed goal id -> monotonic ns its request was seen on the bus
    measured: dict[str, float] = {}  # the dummy's latest positions
    with Stack(port or bus.free_port()) as stack:
        stack.extractor(source)
        stack.commander()
        stack.hal_dummy(source, obstacle=obstacle)
        try:
            stack.wait_ready(hand, timeout=timeout_s)
        except (TimeoutError, RuntimeError) as e:
            raise LogError(f"the dummy stack for {hand} did not come up: {e}") from None
        session = stack.session
        assert session is not None
        keys = space.hand(hand)

        def on_request(sample: zenoh.Sample) -> None:
            arrivals.setdefault(str(sample.key_expr).split("/")[-2], time.monotonic_ns())

        def on_state(st: HandState, _sample: zenoh.Sample) -> None:
            measured.update(zip(st.names, st.position, strict=True))

        sub = session.declare_subscriber(keys.goal_requests, on_request)
        states = bus.TypedSubscriber(session, keys.state, HandState, on_state)
        try:
            with HandClient(session, hand, space) as client:
                sender = _GoalSender(client, schedule, measured, grace_s, ready_by=time.monotonic() + timeout_s)
                sender.run()
        finally:
            sub.undeclare()
            states.close()
    comparisons = _compare(schedule, sender, arrivals, tolerance)
    return GoalReplay(hand, description, tolerance, comparisons, skipped, sender.cancels, sender.max_lag_ms)


SEND, CANCEL = 0, 1  # the kinds of replayed event


@dataclass(frozen=True)
class _Schedule:
    """What goes out when: each recorded request (and each cancel, at the recorded result time of a cancelled
    goal), in ns after the first request, and the goals that had ended before later requests were recorded."""

    requested: list[RecordedGoal]  # in recorded request order
    t0: int  # log time of the first request
    events: list[tuple[int, int, int]]  # (ns after the first request, SEND | CANCEL, goal index), in time order
    # Causality beats the clock: a goal that had ended (other than preempted, which the next request itself
    # does) before a later request was accepted must end before that request is re-sent, or a replayed goal
    # a little slower than the recorded one would be preempted instead of finishing.
    ended_before: list[tuple[int, int]]  # (result log time, goal index), in time order

    @classmethod
    def of(cls, requested: list[RecordedGoal]) -> _Schedule:
        t0 = requested[0].request_ns or 0
        events: list[tuple[int, int, int]] = []
        for i, g in enumerate(requested):
            start = g.request_ns or 0
            events.append((start - t0, SEND, i))
            if g.result is not None and g.result.status == GoalStatus.CANCELLED and g.result_ns is not None:
                events.append((max(g.result_ns, start) - t0, CANCEL, i))
        events.sort()
        ended_before = sorted((g.result_ns, i) for i, g in enumerate(requested)
                              if g.result_ns is not None and g.status != GoalStatus.PREEMPTED)
        return cls(requested, t0, events, ended_before)

    def stops(self, kind: int, i: int) -> int | None:
        """The goal an event stops, if any: the goal a request preempts, or the goal a cancel cancels."""
        if kind == SEND:
            return i - 1 if i and self.requested[i - 1].status == GoalStatus.PREEMPTED else None
        return i

    def end_offset(self, i: int) -> int:
        """ns after the first request when goal ``i`` ended in the recording (the last event if it did not)."""
        recorded_end = self.requested[i].result_ns
        return (recorded_end if recorded_end is not None else self.t0 + self.events[-1][0]) - self.t0


class _GoalSender:
    """Plays a :class:`_Schedule` through a client: paces the events, sends and cancels, waits for results."""

    def __init__(self, client: HandClient, schedule: _Schedule, measured: dict[str, float], grace_s: float, *,
                 ready_by: float) -> None:
        self.client = client
        self.schedule = schedule
        self.measured = measured  # the dummy's latest positions, kept current by a subscriber
        self.grace_s = grace_s
        self.ready_by = ready_by  # monotonic time until which a first request refused for lack of a HAL is retried
        self.new_ids: dict[int, str] = {}
        self.notes: dict[int, str] = {}
        self.results: dict[int, GoalResult | None] = {}
        self.started: dict[int, dict[str, float]] = {}  # goal index -> measured positions when its request went out
        self.cancels = 0
        self.max_lag_ms = 0.0
        self.wall0 = 0.0  # monotonic time of the first request; shifted by every late event (keeps the spacing)
        self._ended = 0  # entries of schedule.ended_before waited for so far

    def due(self, offset_ns: int) -> float:
        return self.wall0 + offset_ns / 1e9

    def result_of(self, i: int) -> GoalResult | None:
        deadline = self.due(self.schedule.end_offset(i)) + self.grace_s
        return self.client.wait(self.new_ids[i], max(0.0, deadline - time.monotonic()))

    def run(self) -> None:
        for n, (offset, kind, i) in enumerate(self.schedule.events):
            if kind == SEND:
                self._await_ended_before(i)
            if n:
                self._pace(offset, self.schedule.stops(kind, i))
            if kind == SEND:
                self._send(i, first=not n)
            elif i in self.new_ids:
                self._cancel(i)
        self._collect()

    def _await_ended_before(self, i: int) -> None:
        ended, request_ns = self.schedule.ended_before, self.schedule.requested[i].request_ns or 0
        while self._ended < len(ended) and ended[self._ended][0] < request_ns:
            j = ended[self._ended][1]
            if j in self.new_ids and j not in self.results and (r := self.result_of(j)) is not None:
                self.results[j] = r
            self._ended += 1

    def _pace(self, offset: int, stops: int | None) -> None:
        if stops is not None and stops in self.new_ids:
            # Where a moving goal was stopped depends on how fast it moved, which a busy host changes:
            # the event goes out when the replayed goal is where the recorded one was stopped.
            self._stopped_at_recorded_position(stops, self.due(offset) + STOP_WAIT_MAX_S)
            self.wall0 = time.monotonic() - offset / 1e9  # the following events keep their spacing from here
            return
        delay = self.due(offset) - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self.max_lag_ms = max(self.max_lag_ms, -delay * 1e3)
            self.wall0 -= delay

    def _stopped_at_recorded_position(self, j: int, latest_s: float) -> None:
        """Wait until replayed goal ``j`` has moved as far as the recorded one had when something stopped it
        (a preempting request, a cancel), on its joint that moved most; at the latest until ``latest_s``."""
        recorded_result, start = self.schedule.requested[j].result, self.started.get(j, {})
        if recorded_result is None:
            return
        moves = {q: p - start[q] for q, p in recorded_result.positions.items() if q in start}
        joint = max(moves, key=lambda q: abs(moves[q]), default=None)
        if joint is None or abs(moves[joint]) < STOP_MOTION_MIN:
            time.sleep(max(0.0, latest_s - time.monotonic()))  # it hardly moved: time is all there is
            return
        target, sign = recorded_result.positions[joint], math.copysign(1.0, moves[joint])
        while time.monotonic() < latest_s and (self.measured.get(joint, target) - target) * sign < 0:
            time.sleep(0.0005)

    def _send(self, i: int, *, first: bool) -> None:
        request = self.schedule.requested[i].request
        assert request is not None
        self.started[i] = dict(self.measured)
        while True:
            sent_at = time.monotonic()
            try:
                self.new_ids[i] = self.client.send(request)
            except bus.RpcError as e:
                # Alive is not yet fed: the commander may not have had a state of the HAL.
                if first and e.code == ErrorCode.NO_HAL and sent_at < self.ready_by:
                    time.sleep(0.05)
                    continue
                self.notes[i] = f"not accepted: {e}"
            break
        if first:
            self.wall0 = sent_at

    def _cancel(self, i: int) -> None:
        try:
            self.client.cancel(self.new_ids[i])
            self.cancels += 1
        except bus.RpcError as e:
            self.notes[i] = f"cancel refused ({e})"  # it had already ended

    def _collect(self) -> None:
        for i in range(len(self.schedule.requested)):
            if i not in self.new_ids:
                self.results[i] = None
            elif self.results.get(i) is None:
                self.results[i] = self.result_of(i)
            if self.results[i] is None and i not in self.notes:
                self.notes[i] = f"no result within {self.grace_s:g} s of the recorded one"


def _compare(schedule: _Schedule, sender: _GoalSender, arrivals: dict[str, int],
             tolerance: float) -> list[GoalComparison]:
    """Each recorded goal against its replay: status, final positions, and the spacing of the requests as they
    reached the bus (``arrivals``) against the recorded spacing."""
    requested, new_ids = schedule.requested, sender.new_ids
    comparisons: list[GoalComparison] = []
    for i, g in enumerate(requested):
        result = sender.results.get(i)
        err, missing = position_difference(g.result, result)
        new_id = new_ids.get(i)
        offset = (g.request_ns or 0) - schedule.t0
        spacing: float | None = None
        previous = new_ids.get(i - 1) if i else None
        if i and new_id in arrivals and previous in arrivals:
            assert new_id is not None and previous is not None
            recorded_gap = (g.request_ns or 0) - (requested[i - 1].request_ns or 0)
            spacing = ((arrivals[new_id] - arrivals[previous]) - recorded_gap) / 1e6
        note = sender.notes.get(i, "")
        if g.result is None:
            note = "; ".join(filter(None, [note, "no recorded result (still running when the log ended)"]))
        comparisons.append(GoalComparison(
            g.goal_id, g.status, result.status.value if result else None, err, new_id, missing, tolerance,
            compared=g.result is not None, offset_s=offset / 1e9, spacing_error_ms=spacing, note=note))
    return comparisons
