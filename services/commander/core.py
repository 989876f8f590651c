"""The commander's pure core: grasp goals → smooth, limited set-point streams, and goal outcomes.

No Zenoh here: the service feeds HandState samples and wall time in, and publishes what comes out.
One `HandController` per hand keeps the reference of every actuated joint; a goal changes only the joints
its action sets (the others hold their reference), along a synchronised minimum-jerk trajectory whose
peak velocity respects each joint's limit. A goal is a list of phases — one for most actions, one per step
for a timed action — each waiting, moving to its target, and waiting again.

Over the ~400-line guide on purpose: `HandController` is one state machine per hand (plan, move, judge, finish)
whose steps share its goal and reference; the stepper that moves many hands at once sits beside it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from schemas import ActionCatalog, HandInfo, PinchLoose, PinchTight
from schemas.catalog import Action, Timed
from schemas.hand import DEFAULT_VELOCITY
from schemas.messages import (
    BlockedBy,
    ErrorCode,
    Fault,
    GoalFeedback,
    GoalResult,
    GoalStatus,
    GraspGoal,
    HandState,
    JointSetpoint,
    OnStall,
    PhaseResult,
)
from zee.catalog.actions import ActionIndex
from zee.errors import RpcError

# No progress for this long while the reference is ahead, and no contact reported → stalled ... (A contact the
# HAL reports ends a closing motion at once; this only catches joints that stop without one, so it can afford
# to wait out a loaded host.)
STALL_SECONDS = 0.75
STALL_SAMPLES = 10  # ... seen in this many states at least: a frozen stream or host is not a stall
JUDGE_GAP_S = 0.1  # a motion not judged for this long restarts its stall clock
FEEDBACK_PERIOD_S = 0.04  # 25 Hz feedback is plenty for people and UIs
MIN_TOLERANCE = 2e-3  # rad — completion tolerance floor of a revolute joint
# m — of a prismatic one: 2 mm let a 20 mm aperture goal succeed at 18 mm (two jaws, 1 mm short each); half a
# millimetre is still above half the position step of servo grippers (Robotiq's 255 steps: 0.2 mm on a Hand-E,
# 0.33 mm on 85 mm of a 2F-85 jaw), so a target between two steps is reached.
MIN_TOLERANCE_PRISMATIC = 5e-4
TOLERANCE_FRACTION = 0.005  # of the joint range
APERTURE_SLACK = 1e-3  # m: a hair beyond the open gap still means "open", below the closest means "closed"
PEAK_VELOCITY_FACTOR = 1.875  # minimum-jerk peak velocity = 1.875 · distance / duration
# A goal without a deadline gets one: its waits plus DEADLINE_FACTOR × its planned motion plus DEADLINE_SLACK_S.
# Generous (a slow hand, a loaded host), but every goal ends.
DEADLINE_FACTOR = 2.0
DEADLINE_SLACK_S = 5.0
SUCCESS = (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)
# What most states say (shared, so that taking a state allocates nothing for them):
NOTHING_STALLED: frozenset[str] = frozenset()
NOT_SAID: Mapping[str, BlockedBy] = MappingProxyType({})


def clamp(values: np.ndarray, lower: np.ndarray | float, upper: np.ndarray | float) -> np.ndarray:
    """``values`` limited to [lower, upper], as a new array (two ufuncs: cheaper than np.clip on small arrays)."""
    return np.minimum(np.maximum(values, lower), upper)


def minimum_jerk(now: float, since: np.ndarray, pace: np.ndarray) -> np.ndarray:
    """How far along its minimum-jerk path (0 → 1) each motion begun at ``since`` is at ``now``
    (``pace``: 1 / its duration)."""
    tau = clamp((now - since) * pace, 0.0, 1.0)
    return tau * tau * tau * (10.0 + tau * (6.0 * tau - 15.0))


def closure_for_aperture(action: PinchTight | PinchLoose, aperture: float) -> float:
    """Smallest closure (%) at which the tips are at most `aperture` apart (inverse of the table)."""
    closures, apertures = action.aperture.closure, action.aperture.aperture
    if aperture > apertures[0] + APERTURE_SLACK:
        raise RpcError(
            ErrorCode.OUT_OF_RANGE,
            f"{action.name} {'-'.join(action.elements)} opens to {apertures[0]:.4f} m at most (asked {aperture:.4f} m)",
        )
    if aperture >= apertures[0]:
        return 0.0
    if aperture < apertures[-1] - APERTURE_SLACK:
        raise RpcError(
            ErrorCode.OUT_OF_RANGE,
            f"{action.name} {'-'.join(action.elements)} cannot close below {apertures[-1]:.4f} m "
            f"(asked {aperture:.4f} m)",
        )
    for k in range(1, len(closures)):
        if apertures[k] <= aperture:
            a0, a1 = apertures[k - 1], apertures[k]
            t = 1.0 if a0 == a1 else (a0 - aperture) / (a0 - a1)
            return closures[k - 1] + t * (closures[k] - closures[k - 1])
    return 100.0


class OwnSetpoint(JointSetpoint):
    """A set-point this commander builds. Valid by construction — the model's joint names, positions inside finite
    limits, limits from a validated request — so only its positions' finiteness is checked (one C call), not every
    field as JointSetpoint does for a message from elsewhere (~3 µs a set-point). It encodes to the same bytes, and
    the HAL validates it when it decodes it."""

    def __post_init__(self) -> None:
        if not math.isfinite(sum(self.position)):  # a NaN or an infinity anywhere makes the sum one
            raise ValueError("`position` contains a non-finite value")


@dataclass
class Phase:
    action: str
    elements: list[str]
    closure: float
    wait_before: float
    wait_after: float
    joints: list[int]  # indices into the actuated joints
    target: np.ndarray
    status: GoalStatus | None = None
    reason: str = ""  # why the motion ended as it did (holding what, stalled where)
    started_ns: int = 0
    finished_ns: int = 0
    index: np.ndarray = field(init=False)  # `joints` as an index array: numpy indexes with it directly

    def __post_init__(self) -> None:
        self.index = np.array(self.joints, dtype=np.intp)

    def result(self) -> PhaseResult:
        assert self.status is not None
        return PhaseResult(self.action, self.elements, self.closure, self.status, self.started_ns, self.finished_ns)


@dataclass(frozen=True)
class Motion:
    """A phase's motion, over all the hand's actuated joints: one row of the arrays a tick steps hands with.

    The joints the phase does not move have ``moving`` False, ``start`` and ``target`` at their reference (so
    ``delta`` 0: the reference is ``start + fraction × delta`` on every joint), and an infinite tolerance.
    """

    start: np.ndarray
    delta: np.ndarray  # target - start
    target: np.ndarray
    tolerance: np.ndarray
    moving: np.ndarray  # bool
    since: float  # when it began (the caller's clock)
    duration: float  # planned, s

    @property
    def pace(self) -> float:
        """1 / duration. (A motion planned for no time has no distance to go: any pace takes it there.)"""
        return 1.0 / max(self.duration, 1e-9)

    @property
    def span(self) -> float:
        return float(np.abs(self.delta).sum())


@dataclass
class Goal:
    goal_id: str
    request: GraspGoal
    phases: list[Phase]
    accepted_at: float
    index: int = 0  # current phase
    stage: str = "before"  # before | moving | after
    stage_since: float = 0.0
    motion: Motion | None = None  # of the current phase, once it moves
    best_error: float = math.inf
    last_progress_at: float = 0.0
    samples_without_progress: int = 0
    judged_at: float = 0.0  # when its motion was last judged
    holding: bool = False  # stalled with on_stall=hold: keep pushing, stop judging stalls
    deadline: float = math.inf  # seconds from acceptance: the request's, or derived from the planned motion
    default_deadline: bool = False  # the request gave none
    last_feedback_at: float = -math.inf
    # The set-points' max_effort and max_velocity (shared by them, never changed), for phase `limits_of`:
    limits: tuple[list[float] | None, list[float] | None] = (None, None)
    limits_of: int = -1

    @property
    def phase(self) -> Phase:
        return self.phases[self.index]

    @property
    def duration(self) -> float:
        """The planned duration of the current motion, s (0 before it moves)."""
        return self.motion.duration if self.motion is not None else 0.0


@dataclass
class Tick:
    """What one step of a controller wants published."""

    setpoint: JointSetpoint | None = None
    feedback: GoalFeedback | None = None
    results: list[GoalResult] = field(default_factory=list)


def completion_tolerance(kind: str, lower: float, upper: float) -> float:
    """How near its target a joint of this type and range must come for its motion to be done (rad, or m for a
    prismatic one)."""
    return max(TOLERANCE_FRACTION * (upper - lower), MIN_TOLERANCE_PRISMATIC if kind == "prismatic" else MIN_TOLERANCE)


class HandController:
    """Goal execution for one hand."""

    def __init__(self, info: HandInfo, catalog: ActionCatalog) -> None:
        self.hand = info.hand
        self.info = info
        self.actions = ActionIndex(info.hand, catalog.actions)
        joints = {j.name: j for j in info.joints}
        self.names = list(info.actuated)
        self.lower = np.array([joints[n].lower for n in self.names])
        self.upper = np.array([joints[n].upper for n in self.names])
        # (The model already gives the default to joints without a limit; a HandInfo from elsewhere may carry 0.)
        self.velocity = np.array([joints[n].velocity if joints[n].velocity > 0 else DEFAULT_VELOCITY
                                  for n in self.names])
        self.effort = np.array([joints[n].effort for n in self.names])
        self.open = np.array([joints[n].open for n in self.names])
        self.tolerance = np.array([completion_tolerance(joints[n].type, joints[n].lower, joints[n].upper)
                                   for n in self.names])
        self.index = {n: i for i, n in enumerate(self.names)}
        self.reference: np.ndarray | None = None  # set from the first measured state
        self.measured: np.ndarray | None = None
        self.measured_at = -math.inf  # when `measured` arrived (the caller's clock)
        self._effort: list[float] = []  # the latest state's efforts, in the HAL's order
        self.stalled: frozenset[str] = NOTHING_STALLED
        self._blocked_by: Mapping[str, BlockedBy] = NOT_SAID  # what blocks each stalled joint, when the HAL says
        # +1 / -1: the way each joint closes (from its open value towards its closed bound)
        self.closing = np.sign(np.array([joints[n].closed - joints[n].open for n in self.names]))
        self.fatal: Fault | None = None  # the first fatal fault of the latest state
        self._fresh = False  # a state arrived since the last step
        self._state_names: list[str] | None = None  # the HAL's joint order, and where ours sit in it
        self._order = np.zeros(0, dtype=np.intp)
        self._in_order = False
        self.goal: Goal | None = None
        self._stepper: Stepper | None = None  # for step(): its motion, stacked once
        self.seq = 0
        self._goal_count = 0

    def update_catalog(self, catalog: ActionCatalog) -> None:
        self.actions = ActionIndex(self.hand, catalog.actions)

    # ------------------------------------------------------------------------------------ goals in

    def new_goal_id(self) -> str:
        self._goal_count += 1
        return f"{self.hand}-{time.time_ns():x}-{self._goal_count}"

    def _phase(self, name: str, elements: list[str], closure: float | None, aperture: float | None,
               wait_before: float = 0.0, wait_after: float = 0.0, action: Action | None = None) -> Phase:
        action = action or self.actions.resolve(name, elements)
        if isinstance(action, Timed):
            raise RpcError(ErrorCode.BAD_REQUEST, f"'{name}': a timed action cannot be a step of another")
        if aperture is not None:
            if not isinstance(action, PinchTight | PinchLoose):
                message = f"'{action.name}' is not a pinch: give a closure, not an aperture"
                raise RpcError(ErrorCode.BAD_REQUEST, message)
            closure = closure_for_aperture(action, aperture)
        closure = float(closure or 0.0)
        unknown = [j for j in action.targets if j not in self.index]
        if unknown:
            raise RpcError(ErrorCode.INTERNAL, f"catalog names joints the model lacks: {unknown}")
        joints = [self.index[j] for j in action.targets]
        full = np.array(list(action.targets.values()))
        target = clamp(self.open[joints] + closure / 100.0 * (full - self.open[joints]),
                         self.lower[joints], self.upper[joints])
        return Phase(action.name, list(action.elements), closure, wait_before, wait_after, joints, target)

    def plan(self, request: GraspGoal) -> list[Phase]:
        """The phases of a goal; RpcError when the request cannot be served."""
        action = self.actions.resolve(request.action, list(request.elements))
        if not isinstance(action, Timed):
            if request.closure is None and request.aperture is None:
                raise RpcError(ErrorCode.BAD_REQUEST,
                               f"'{action.name}': give a closure (0-100 %), or for a pinch an aperture")
            return [self._phase(request.action, list(request.elements), request.closure, request.aperture,
                                action=action)]
        if request.aperture is not None:
            raise RpcError(ErrorCode.BAD_REQUEST, f"'{action.name}' is timed: give a closure, not an aperture")
        scale = (request.closure if request.closure is not None else 100.0) / 100.0
        return [self._phase(s.action, list(s.elements), s.closure * scale, None, s.wait_before, s.wait_after)
                for s in action.steps]

    def start(self, request: GraspGoal, now: float, goal_id: str | None = None,
              send: Callable[[JointSetpoint], None] | None = None) -> tuple[Goal, Tick]:
        """Accept a goal (preempting the running one). The tick carries its first set-point.

        ``send``, if given, gets that set-point as soon as it exists (and the tick then carries none):
        the preempted goal's result and the first judgement are built after it has left.
        """
        if self.reference is None and self.measured is not None:  # a state came, no tick yet
            self.reference = clamp(self.measured, self.lower, self.upper)
        if self.reference is None:
            raise RpcError(ErrorCode.NO_HAL, f"no state received yet from the HAL of {self.hand}")
        if self.fatal is not None:  # the hand is not under control: a goal would only be aborted
            raise RpcError(ErrorCode.HAL_FAULT, f"the HAL of {self.hand} reports {self.fatal.code}: "
                                                f"{self.fatal.message}".rstrip(": "))
        phases = self.plan(request)
        previous = self.goal
        goal = self.goal = Goal(goal_id or self.new_goal_id(), request, phases, now, stage_since=now)
        try:
            self._advance(goal, now, judge=False)  # a phase without wait starts moving at once: nothing can end yet
            setpoint = self._setpoint(now)
        except Exception:  # refused after all: the running goal goes on (and still gets its result)
            self.goal = previous
            raise
        tick = Tick(setpoint if send is None else None)
        if send is not None:
            send(setpoint)
        if previous is not None:
            tick.results.append(self._finish(GoalStatus.PREEMPTED, "a newer goal took over", now, previous))
        if goal.request.deadline_s is not None:
            goal.deadline = goal.request.deadline_s
        else:
            goal.deadline, goal.default_deadline = self._default_deadline(goal), True
        finished = self._advance(goal, now)  # already there?
        if finished is not None:
            tick.results.append(finished)
        return goal, tick

    def _default_deadline(self, goal: Goal) -> float:
        """Waits + DEADLINE_FACTOR × the planned motion (phase after phase, from the reference) + slack."""
        assert self.reference is not None
        pose = self.reference.copy()
        waits = motion = 0.0
        for phase in goal.phases:
            velocity = self.velocity[phase.index]
            if goal.request.max_velocity is not None:
                velocity = np.minimum(velocity, goal.request.max_velocity)
            distance = np.abs(phase.target - pose[phase.index])
            motion += float(np.max(PEAK_VELOCITY_FACTOR * distance / velocity, initial=0.0))
            waits += phase.wait_before + phase.wait_after
            pose[phase.index] = phase.target
        return waits + DEADLINE_FACTOR * motion + DEADLINE_SLACK_S

    def abort(self, reason: str, now: float) -> GoalResult | None:
        """End the running goal as aborted (if any) and re-read the reference from the next state.

        For faults outside the hand's control (its states stopped, a failure in this controller)."""
        result = self._finish(GoalStatus.ABORTED, reason, now) if self.goal is not None else None
        self.reference = None
        return result

    def cancel(self, goal_id: str | None, now: float) -> GoalResult:
        goal = self.goal
        if goal is None or (goal_id is not None and goal_id != goal.goal_id):
            raise RpcError(ErrorCode.UNKNOWN_GOAL, f"no running goal {goal_id or ''} on {self.hand}".replace("  ", " "))
        self._hold_measured(goal.phase)  # stop where the hand is
        return self._finish(GoalStatus.CANCELLED, "cancelled by request", now)

    def hal_lost(self, now: float) -> GoalResult | None:
        """The HAL vanished: abort the running goal; forget the reference (re-read from the next HAL)."""
        result = self._finish(GoalStatus.ABORTED, "hal lost", now) if self.goal is not None else None
        self.reference = None
        self.measured = None
        self._state_names = None
        return result

    # ----------------------------------------------------------------------------------- state in

    def on_state(self, state: HandState, now: float) -> Tick:
        """Take a measured state and step at once (a controller clocked by its HAL's states)."""
        self.observe(state, now)
        return self.step(now)

    def observe(self, state: HandState, now: float) -> bool:
        """Take a measured state; False (and nothing changes) if it lacks an actuated joint."""
        if state.names != self._state_names:
            where = {n: i for i, n in enumerate(state.names)}
            if any(n not in where for n in self.names):
                return False
            self._state_names = list(state.names)
            self._order = np.array([where[n] for n in self.names], dtype=np.intp)
            self._in_order = self._state_names == self.names  # the usual case: no reordering
        if len(state.position) != len(self._state_names):
            return False
        position = np.array(state.position, dtype=float)
        self.measured = position if self._in_order else position[self._order]
        self._effort = state.effort if len(state.effort) == len(self._state_names) else []
        self.stalled = frozenset(state.stalled) if state.stalled else NOTHING_STALLED
        self._blocked_by = dict(zip(state.stalled, state.blocked_by, strict=True)) if state.blocked_by else NOT_SAID
        self.fatal = next((f for f in state.faults if f.fatal), None) if state.faults else None
        self.measured_at = now
        self._fresh = True
        return True

    def step(self, now: float, judge: bool = True) -> Tick:
        """One control tick: the next set-point and any feedback/result.

        Motion is judged (progress, stall) only on a state measured since the previous tick, so a
        tick faster than the HAL, or a frozen stream, never counts as "no progress"; ``judge`` False
        holds every verdict for this tick (the caller knows its set-points may not be arriving).
        (A `Stepper` steps many hands this way at once.)
        """
        self._stepper = self._stepper or Stepper()
        tick = self._stepper.step([self], now, judge)[0]
        if isinstance(tick, Exception):
            raise tick
        return tick

    # -------------------------------------------------------------------------------------- inside

    def _begin_tick(self, now: float, judge: bool) -> tuple[Tick | None, bool]:
        """The part of a tick taken hand by hand, and whether a fresh state is to be judged. The tick is
        None when the hand's goal is moving: its motion is then stepped with the other hands' (`Stepper`)."""
        if self.measured is None:
            return Tick(), False
        fresh, self._fresh = self._fresh and judge, False
        if self.fatal is not None and self.goal is not None:
            # The hand is not under control: judging its motion would only invent a stall.
            self.reference = clamp(self.measured, self.lower, self.upper)
            fatal = self.fatal
            result = self._finish(GoalStatus.ABORTED, f"hal fault {fatal.code}: {fatal.message}".strip(), now)
            return Tick(self._setpoint(now), None, [result]), fresh
        if self.reference is None:
            self.reference = clamp(self.measured, self.lower, self.upper)
        goal = self.goal
        if goal is not None and goal.stage == "moving" and not self._past_deadline(goal, now):
            return None, fresh
        tick = Tick(self._setpoint(now))
        if goal is not None:
            self._end_tick(tick, goal, now, self._advance(goal, now, judge=fresh))
        return tick, fresh

    def _end_tick(self, tick: Tick, goal: Goal, now: float, result: GoalResult | None) -> None:
        """The goal's result, or its feedback when one is due."""
        if result is not None:
            tick.results.append(result)
        elif now - goal.last_feedback_at >= FEEDBACK_PERIOD_S:
            goal.last_feedback_at = now
            tick.feedback = GoalFeedback(goal.goal_id, time.time_ns(), self._progress(goal), self._phase_name(goal),
                                         self._positions(goal))

    @staticmethod
    def _past_deadline(goal: Goal, now: float) -> bool:
        # (A goal holding with on_stall=hold keeps holding until it is cancelled: the user's choice.)
        return now - goal.accepted_at > goal.deadline and not (goal.holding and goal.default_deadline)

    def _advance(self, goal: Goal, now: float, judge: bool = True,
                 verdict: tuple[GoalStatus, str] | None = None) -> GoalResult | None:
        """Move the goal through its stages; the result when it ends. ``judge``: a fresh measurement;
        ``verdict``: the outcome of the current motion, judged already (by a `Stepper`)."""
        if self._past_deadline(goal, now):
            self._hold_measured(goal.phase)
            why = " (the default: no deadline given)" if goal.default_deadline else ""
            return self._finish(GoalStatus.DEADLINE_EXCEEDED, f"not reached within {goal.deadline:.3g} s{why}", now)
        while True:
            phase = goal.phase
            if goal.stage == "before":
                if now - goal.stage_since < phase.wait_before or self.measured is None:
                    return None
                self._begin_motion(goal, now)
            if goal.stage == "moving":
                outcome, verdict = verdict or (self._judge(goal, now) if judge else None), None
                if outcome is None:
                    return None
                status, reason = outcome
                phase.status, phase.reason, phase.finished_ns = status, reason, time.time_ns()
                if status not in SUCCESS:
                    return self._finish(status, reason, now)
                goal.stage, goal.stage_since = "after", now
            if goal.stage == "after":
                if now - goal.stage_since < phase.wait_after:
                    return None
                if goal.index + 1 == len(goal.phases):
                    held = [p.reason for p in goal.phases if p.status == GoalStatus.HOLDING_OBJECT]
                    status = GoalStatus.HOLDING_OBJECT if held else GoalStatus.SUCCEEDED
                    return self._finish(status, held[-1] if held else "", now)
                goal.index += 1
                goal.stage, goal.stage_since = "before", now

    def _begin_motion(self, goal: Goal, now: float) -> None:
        assert self.measured is not None
        phase = goal.phase
        joints = phase.index
        # Start from where the hand is: after a grasp the reference may sit inside the object, ahead of the
        # blocked joints, and a trajectory from there would first push on.
        # Clipped, so that the whole path (start → target, both inside the limits) stays inside them.
        start = clamp(self.measured[joints], self.lower[joints], self.upper[joints])
        velocity = self.velocity[joints]
        if goal.request.max_velocity is not None:
            velocity = np.minimum(velocity, goal.request.max_velocity)
        duration = float(np.max(PEAK_VELOCITY_FACTOR * np.abs(phase.target - start) / velocity, initial=0.0))
        assert self.reference is not None
        # The joints the phase leaves alone stay at their reference: there, start = target and the path is still.
        start_row, target = self._row(joints, start, self.reference), self._row(joints, phase.target, self.reference)
        goal.motion = Motion(start_row, target - start_row, target, self._row(joints, self.tolerance[joints], np.inf),
                             self._row(joints, True, False), now, duration)
        goal.best_error, goal.last_progress_at, goal.holding = math.inf, now, False
        goal.samples_without_progress, goal.judged_at = 0, now
        goal.stage, goal.stage_since = "moving", now
        phase.started_ns = time.time_ns()

    def _row(self, joints: np.ndarray, values: np.ndarray | bool, fill: np.ndarray | float | bool) -> np.ndarray:
        """``values`` at ``joints``, ``fill`` (a value, or one per joint) at the hand's other actuated joints."""
        row = np.broadcast_to(fill, len(self.names)).copy()
        row[joints] = values
        return row

    def _setpoint(self, now: float) -> JointSetpoint:
        assert self.reference is not None
        goal = self.goal
        # The reference never leaves the limits: every write keeps it inside them (see _hold_measured and
        # _begin_motion), which spares a clip per tick.
        if goal is not None and goal.stage == "moving":
            motion = goal.motion
            assert motion is not None
            fraction = minimum_jerk(now, np.array(motion.since), np.array(motion.pace))
            self.reference[:] = motion.start + fraction * motion.delta
        return self._setpoint_message(self.reference.tolist())

    def _setpoint_message(self, position: list[float]) -> JointSetpoint:
        """The set-point of ``position`` (the reference), with the running goal's limits."""
        goal = self.goal
        self.seq += 1
        if goal is None:
            return OwnSetpoint(self.hand, self.seq, time.time_ns(), self.names, position)
        if goal.limits_of != goal.index:  # the same for every set-point of a phase: made once
            request, joints, max_effort = goal.request, goal.phase.index, None
            if request.max_effort is not None:
                limit = self.effort.copy()
                limit[joints] = np.minimum(limit[joints], request.max_effort)
                max_effort = limit.tolist()
            max_velocity = (np.minimum(self.velocity, request.max_velocity).tolist()
                            if request.max_velocity is not None else None)
            goal.limits, goal.limits_of = (max_effort, max_velocity), goal.index
        return OwnSetpoint(self.hand, self.seq, time.time_ns(), self.names, position, goal.goal_id, None, *goal.limits)

    def _hold_measured(self, phase: Phase) -> None:
        """Set the reference of the phase's joints to where they are (inside the limits)."""
        if self.measured is not None and self.reference is not None:
            joints = phase.index
            self.reference[joints] = clamp(self.measured[joints], self.lower[joints], self.upper[joints])

    def _judge(self, goal: Goal, now: float) -> tuple[GoalStatus, str] | None:
        """The outcome of the current motion, or None while it goes on."""
        assert self.measured is not None and goal.motion is not None
        motion = goal.motion
        error = np.abs(motion.target - self.measured)
        within = bool((error <= motion.tolerance).all())
        return self._verdict(goal, now, within, float(np.where(motion.moving, error, 0.0).sum()))

    def _verdict(self, goal: Goal, now: float, within: bool, total: float) -> tuple[GoalStatus, str] | None:
        """The outcome of the current motion, its joints all ``within`` tolerance of their target or not,
        ``total`` away from it (the sum over its joints); None while it goes on."""
        assert goal.motion is not None
        if within and now - goal.motion.since >= goal.motion.duration:
            return GoalStatus.SUCCEEDED, ""
        if now - goal.judged_at > JUDGE_GAP_S:
            # Not judged for a while (this commander or the HAL's stream stalled, the link came back): the hand
            # had no set-points to follow, so its progress is timed from now.
            goal.last_progress_at, goal.samples_without_progress = now, 0
        goal.judged_at = now
        if total < goal.best_error - 1e-4:
            goal.best_error, goal.last_progress_at, goal.samples_without_progress = total, now, 0
        else:
            goal.samples_without_progress += 1
        maybe_stuck = now - goal.last_progress_at >= STALL_SECONDS and goal.samples_without_progress >= STALL_SAMPLES
        if goal.holding or not (self.stalled or maybe_stuck):
            return None  # the common case, kept cheap: nothing can have stalled
        return self._judge_blocked(goal, now, maybe_stuck)

    def _judge_blocked(self, goal: Goal, now: float, maybe_stuck: bool) -> tuple[GoalStatus, str] | None:
        """The outcome of a motion that may be blocked (the HAL reports stalled joints, or no progress)."""
        assert self.measured is not None and self.reference is not None
        joints, target = goal.phase.index, goal.phase.target
        measured = self.measured[joints]
        tolerance = self.tolerance[joints]
        # A joint counts as blocked only while its reference is ahead of it, towards the target: a stall flag
        # left over from a previous grasp, or a joint moving away from the contact, does not.
        direction = np.sign(target - measured)
        lag = self.reference[joints] - measured
        lagging = (np.abs(lag) > tolerance) & (np.sign(lag) == direction)
        lagging_names = [self.names[i] for i, lags in zip(goal.phase.joints, lagging, strict=True) if lags]
        blocked = [n for n in lagging_names if n in self.stalled]
        if blocked:
            # Held only by fingers pushing in their closing direction: a joint blocked on its way towards open
            # holds nothing, and the goal did not reach its pose.
            closing = {self.names[i] for i, d in zip(goal.phase.joints, direction, strict=True)
                       if d != 0 and d == self.closing[i]}
            held = [n for n in blocked if n in closing]
            if not held and not maybe_stuck:
                return None  # moving on towards open: a stall flag left from the grasp, or a contact it slides off
            if not held:
                self._hold_measured(goal.phase)
                what = self._what_blocks(blocked) or "contact"
                return GoalStatus.STALLED, f"blocked while opening: {', '.join(blocked)} (by {what})"
            what = self._what_blocks(held)
            why = f"holding {what} (blocked: {', '.join(held)})" if what else f"blocked by contact: {', '.join(held)}"
            match goal.request.on_stall:
                case OnStall.SUCCEED:  # keep the reference where it is: the grip keeps the force it reached
                    return GoalStatus.HOLDING_OBJECT, why
                case OnStall.ABORT:  # stop pushing: hold where the hand is
                    self._hold_measured(goal.phase)
                    return GoalStatus.STALLED, why
                case OnStall.HOLD:  # keep pushing towards the target until cancel, preemption or deadline
                    goal.holding = True
                    return None
        if maybe_stuck and lagging_names:
            # No contact reported: nothing is held, the joints just do not follow (a motor fault, a limit the
            # HAL enforces, a hand too slow for the motion).
            self._hold_measured(goal.phase)
            where = ", ".join(f"{self.names[i]} at {m:.4g} (target {t:.4g})"
                              for i, m, t, lags in zip(goal.phase.joints, measured, target, lagging, strict=True)
                              if lags)
            return GoalStatus.STALLED, f"no progress for {now - goal.last_progress_at:.2f} s without contact: {where}"
        return None

    def _what_blocks(self, joints: list[str]) -> str:
        """What the HAL says blocks ``joints``: "an object", "another finger", or "" when it does not say."""
        by = {self._blocked_by.get(n, BlockedBy.UNKNOWN) for n in joints}
        if BlockedBy.OBJECT in by:
            return "an object"
        return "another finger" if by == {BlockedBy.FINGER} else ""

    def _phase_name(self, goal: Goal) -> str | None:
        if len(goal.phases) == 1:
            return None
        phase = goal.phase
        return f"{goal.index + 1}/{len(goal.phases)} {phase.action} {' '.join(phase.elements)}".rstrip()

    def _progress(self, goal: Goal) -> float:
        assert self.measured is not None
        done = 0.0
        if goal.stage == "after":
            done = 1.0
        elif goal.stage == "moving" and goal.motion is not None:
            span = goal.motion.span
            remaining = float(np.sum(np.abs(goal.phase.target - self.measured[goal.phase.joints])))
            done = 1.0 if span <= 1e-12 else min(max(1.0 - remaining / span, 0.0), 1.0)
        return 100.0 * (goal.index + done) / len(goal.phases)

    def _positions(self, goal: Goal) -> dict[str, float]:
        assert self.measured is not None
        joints = sorted({i for p in goal.phases for i in p.joints})
        return {self.names[i]: float(self.measured[i]) for i in joints}

    def _finish(self, status: GoalStatus, reason: str, now: float, goal: Goal | None = None) -> GoalResult:
        """End ``goal`` (the running one by default) and build its result."""
        goal = goal or self.goal
        assert goal is not None
        if goal is self.goal:
            self.goal = None
        for phase in goal.phases:  # the phases that had not ended share the goal's fate (started_ns 0: never began)
            if phase.status is None:
                phase.status, phase.finished_ns = status, time.time_ns() if phase.started_ns else 0
        joints = sorted({i for p in goal.phases for i in p.joints})
        positions = self._positions(goal) if self.measured is not None else {}
        efforts = {self.names[i]: float(self._effort[self._order[i]]) if self._effort else 0.0 for i in joints}
        final = {}  # the pose the goal was heading to: each joint's target in the last phase that set it
        for phase in goal.phases:
            final.update({i: float(t) for i, t in zip(phase.joints, phase.target, strict=True)})
        error = ({self.names[i]: final[i] - float(self.measured[i]) for i in joints}
                 if self.measured is not None else {})
        phases = [p.result() for p in goal.phases] if len(goal.phases) > 1 else []
        aperture = self._aperture_reached(goal) if goal.request.aperture is not None else None
        return GoalResult(goal.goal_id, time.time_ns(), status, reason, positions, efforts, error, phases, aperture)

    def _aperture_reached(self, goal: Goal) -> float | None:
        """The tip-tip distance of a pinch at the measured pose: the closure the measured joints reached
        (projected on the action's open-to-closed path), read in the action's aperture table."""
        phase = goal.phases[0]
        try:
            action = self.actions.resolve(phase.action, phase.elements)
        except RpcError:  # the catalog changed meanwhile
            return None
        if self.measured is None or not isinstance(action, PinchTight | PinchLoose):
            return None
        start = self.open[phase.index]
        span = np.array(list(action.targets.values())) - start
        norm = float(span @ span)
        if norm == 0.0:
            return None
        closure = 100.0 * float((self.measured[phase.index] - start) @ span) / norm
        return max(float(np.interp(closure, action.aperture.closure, action.aperture.aperture)), 0.0)


class MotionStack:
    """The motions of several hands with as many joints, stacked as arrays (one row a hand); rebuilt only
    when one of the motions changes (a phase begins, a goal ends), not every tick."""

    def __init__(self) -> None:
        self._motions: list[Motion] = []

    def of(self, motions: list[Motion]) -> MotionStack:
        if len(motions) != len(self._motions) or any(a is not b for a, b in zip(motions, self._motions, strict=True)):
            self._motions = motions
            self.start = np.array([m.start for m in motions])
            self.delta = np.array([m.delta for m in motions])
            self.target = np.array([m.target for m in motions])
            self.tolerance = np.array([m.tolerance for m in motions])
            self.moving = np.array([m.moving for m in motions])
            self.since = np.array([m.since for m in motions])
            self.pace = np.array([m.pace for m in motions])
        return self


class Stepper:
    """Steps many hands in one tick: each hand's goal logic on its own, the motions of the moving hands with
    as many joints (hands of one model) together, as rows of arrays — a few array operations per tick for
    all of them instead of a dozen per hand.

    The result for each hand is its `Tick`, or the exception its step raised (the other hands are stepped
    all the same).
    """

    def __init__(self) -> None:
        self._stacks: dict[int, MotionStack] = {}  # by number of joints

    def step(self, controllers: Sequence[HandController], now: float, judge: bool = True) -> list[Tick | Exception]:
        ticks: list[Tick | Exception | None] = []
        moving: dict[int, tuple[list[int], list[HandController], list[bool]]] = {}  # by number of joints
        for k, controller in enumerate(controllers):
            tick: Tick | Exception | None
            try:
                tick, fresh = controller._begin_tick(now, judge)
            except Exception as e:
                tick, fresh = e, False
            ticks.append(tick)
            if tick is None:
                places, hands, judged = moving.setdefault(len(controller.names), ([], [], []))
                places.append(k)
                hands.append(controller)
                judged.append(fresh)
        for width, (places, hands, judged) in moving.items():
            done: list[Tick | Exception]
            try:
                done = self._move(hands, judged, now, self._stacks.setdefault(width, MotionStack()))
            except Exception:  # one hand's rows broke the batch: step each on its own, to tell which
                done = [self._move_one(hand, fresh, now) for hand, fresh in zip(hands, judged, strict=True)]
            for k, tick in zip(places, done, strict=True):
                ticks[k] = tick
        return [t if t is not None else Tick() for t in ticks]

    @classmethod
    def _move_one(cls, controller: HandController, fresh: bool, now: float) -> Tick | Exception:
        try:
            return cls._move([controller], [fresh], now, MotionStack())[0]
        except Exception as e:
            return e

    @staticmethod
    def _move(controllers: list[HandController], fresh: list[bool], now: float,
              stack: MotionStack) -> list[Tick | Exception]:
        """The ticks of hands whose goals are moving (none past its deadline); ``fresh``: whose states to judge."""
        goals, motions, measured = [], [], []
        for controller in controllers:
            goal = controller.goal
            assert goal is not None and goal.motion is not None and controller.measured is not None
            goals.append(goal)
            motions.append(goal.motion)
            measured.append(controller.measured)
        rows = stack.of(motions)
        reference = rows.start + minimum_jerk(now, rows.since, rows.pace)[:, None] * rows.delta
        error = np.abs(rows.target - np.array(measured))
        within = np.logical_and.reduce(error <= rows.tolerance, axis=1).tolist()
        total = np.add.reduce(np.where(rows.moving, error, 0.0), axis=1).tolist()
        positions = reference.tolist()
        ticks: list[Tick | Exception] = []
        for k, controller in enumerate(controllers):
            goal = goals[k]
            try:
                controller.reference = reference[k]
                tick = Tick(controller._setpoint_message(positions[k]))
                verdict = controller._verdict(goal, now, within[k], total[k]) if fresh[k] else None
                result = controller._advance(goal, now, verdict=verdict) if verdict is not None else None
                controller._end_tick(tick, goal, now, result)
                ticks.append(tick)
            except Exception as e:
                ticks.append(e)
        return ticks
