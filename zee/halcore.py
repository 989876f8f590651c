"""The Zenoh-free core of every HAL: joint limits, set-point validation, clamping, the watchdog and state
sequencing (:class:`HalCore`). No I/O, no threads, no transport: :mod:`zee.hal` runs it on the bus."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from schemas.messages import BlockedBy, Fault, FaultCode, HandState, JointSetpoint
from zee.errors import ZeeError
from zee.keys import validate_hand_id

__all__ = ["DEFAULT_RATE_HZ", "DEFAULT_WATCHDOG_S", "BadHal", "HalCore", "JointLimit", "Reference", "Sensed"]

DEFAULT_RATE_HZ = 500.0
DEFAULT_WATCHDOG_S = 0.25  # >100 missed set-points at 500 Hz: the commander has stopped or died


class BadHal(ZeeError, ValueError):
    """A HAL's joints, rate or sensed values are unusable (a ValueError too, as it always was)."""

    code = "bad_hal"


@dataclass(frozen=True)
class JointLimit:
    """Limits of one commanded joint. ``velocity`` and ``effort`` are magnitudes (inf = none)."""

    name: str
    lower: float
    upper: float
    velocity: float = math.inf
    effort: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower <= self.upper):
            raise BadHal(f"joint {self.name!r}: need finite lower <= upper, got {self.lower}, {self.upper}")
        if not (self.velocity > 0 and self.effort > 0):
            raise BadHal(f"joint {self.name!r}: velocity and effort limits must be > 0")


@dataclass
class Sensed:
    """What ``sense()`` returns, in the order of the HAL's joints.

    ``velocity``/``effort`` None means the hand does not measure them. ``faults`` are hand-specific
    faults (over-temperature, ...); ``stalled`` names joints that are blocked.
    """

    position: Sequence[float]
    velocity: Sequence[float] | None = None
    effort: Sequence[float] | None = None
    faults: Sequence[Fault] = ()
    stalled: Sequence[str] = ()
    # What blocks each stalled joint, parallel to ``stalled`` when known: "object" or "finger".
    blocked_by: Sequence[str] = ()
    # Joints measured but not commanded (mimic followers, passive joints): name -> (position, velocity,
    # effort). Published after the commanded joints; set-points cannot name them.
    extra: Mapping[str, tuple[float, float, float]] = field(default_factory=dict)
    # Finger -> contact normal force on its fingertip (N), for hands (or simulations) that measure it.
    contact_force: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Reference:
    """What ``move()`` receives: one value per joint, in joint order, already clamped to the limits.

    ``velocity`` is the signed feed-forward velocity (0 while holding); ``max_effort`` the effort
    limit (inf where none is known). ``holding`` is True when no set-point stream drives the hand
    (before the first set-point, or after the watchdog fired). Arrays are read-only.
    """

    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    max_effort: np.ndarray
    goal_id: str | None = None
    seq: int | None = None  # seq of the last set-point applied; None before any
    holding: bool = True
    max_velocity: np.ndarray | None = None  # the goal's speed limit per joint (<= the limits); None: the limits


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class HalCore:
    """Set-point handling, clamping, watchdog and state sequencing for one hand. No I/O, no threads.

    Times are ``time.monotonic_ns()`` values passed in by the caller, so tests control the clock.
    """

    def __init__(self, hand: str, joints: Sequence[JointLimit], *, watchdog_s: float = DEFAULT_WATCHDOG_S) -> None:
        if not joints:
            raise BadHal("a HAL needs at least one joint")
        self.hand = validate_hand_id(hand)
        self.joints = tuple(joints)
        self.names = tuple(j.name for j in self.joints)
        if len(set(self.names)) != len(self.names):
            raise BadHal("joint names must be unique")
        self.index: Mapping[str, int] = {n: i for i, n in enumerate(self.names)}
        self.lower = np.array([j.lower for j in self.joints], dtype=float)
        self.upper = np.array([j.upper for j in self.joints], dtype=float)
        self.vmax = np.array([j.velocity for j in self.joints], dtype=float)
        self.emax = np.array([j.effort for j in self.joints], dtype=float)
        self.watchdog_ns = int(watchdog_s * 1e9)
        self.seq = 0  # seq of the next state
        self.applied = 0
        self.rejected = 0
        self.stale = 0
        self.clamped = 0
        self._ref: Reference | None = None
        self._last_setpoint_ns: int | None = None
        self._watchdog_fired = False
        self._last_seq: dict[tuple[str | None, str], int] = {}  # {(source, goal id): last seq} of the current goal
        # The session whose set-points drive the hand (zee.provenance): the first to send, replaced
        # only once its stream has stopped for a watchdog period. Others are counted, reported once each.
        self.commander: str | None = None
        self.foreign = 0
        self._foreign_seen: set[str | None] = set()
        self._events: list[Fault] = []  # one-shot faults for the next state

    # ---------------------------------------------------------------- references

    def clamp(
        self, position: np.ndarray, velocity: np.ndarray, max_effort: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Clamp full-length vectors to the joint limits; counts set-points that needed it."""
        p = np.clip(position, self.lower, self.upper)
        v = np.clip(velocity, -self.vmax, self.vmax)
        e = np.clip(max_effort, 0.0, self.emax)
        if not (np.array_equal(p, position) and np.array_equal(v, velocity) and np.array_equal(e, max_effort)):
            self.clamped += 1
        return p, v, e

    def hold_at(self, position: Sequence[float]) -> None:
        """Start holding ``position`` (clamped) if no reference exists yet: the first measured pose."""
        if self._ref is not None:
            return
        p, v, e = self.clamp(np.asarray(position, dtype=float), np.zeros(len(self.names)), self.emax.copy())
        self._ref = Reference(self.names, _frozen(p), _frozen(v), _frozen(e))

    def _reject(self, why: str) -> bool:
        self.rejected += 1
        self.queue_event(Fault(code=FaultCode.SETPOINT_REJECTED, message=why))
        return False

    def queue_event(self, fault: Fault) -> None:
        """Report ``fault`` in the next state only (something happened, rather than is wrong)."""
        if fault not in self._events:
            self._events.append(fault)

    def accept(self, sp: JointSetpoint, now_ns: int, source: str | None = None) -> bool:
        """Apply a set-point received at ``now_ns`` from session ``source``. Joints it does not name keep
        their reference.

        Returns False (and queues a ``setpoint_rejected`` fault) if it is for another hand, names
        unknown joints, or is partial while no reference exists yet. Set-points from another session
        than the bound commander (:attr:`commander`) while its stream is alive are dropped, counted in
        :attr:`foreign` and reported once per session. Reordered set-points of the same source and goal
        (lower seq) are dropped silently and counted in :attr:`stale`.
        """
        if sp.hand != self.hand:
            return self._reject(f"set-point for hand {sp.hand!r} received by {self.hand!r}")
        if source != self.commander and not self._commander_gone(now_ns):
            return self._refuse(source)
        unknown = [n for n in sp.names if n not in self.index]
        if unknown:
            return self._reject(f"unknown joints {unknown}")
        if sp.goal_id is not None:
            if sp.seq <= self._last_seq.get((source, sp.goal_id), -1):
                self.stale += 1
                return False
            self._last_seq = {(source, sp.goal_id): sp.seq}  # only the current goal matters
        self.commander = source
        idx = np.array([self.index[n] for n in sp.names], dtype=int)
        if self._ref is None:
            if len(idx) != len(self.names):
                return self._reject("partial set-point before the hand was ever read")
            p, v, e = np.zeros(len(self.names)), np.zeros(len(self.names)), self.emax.copy()
        else:
            p, v, e = self._ref.position.copy(), self._ref.velocity.copy(), self._ref.max_effort.copy()
            if self._ref.holding:
                v[:] = 0.0  # a stale feed-forward must not come back with a partial set-point
        p[idx] = sp.position
        v[idx] = sp.velocity if sp.velocity is not None else 0.0
        if sp.max_effort is not None:
            e[idx] = sp.max_effort
        p, v, e = self.clamp(p, v, e)
        mv = None
        if sp.max_velocity is not None:  # per joint, at most the joint's limit; joints not named keep theirs
            mv = self.vmax.copy() if self._ref is None or self._ref.max_velocity is None else \
                self._ref.max_velocity.copy()
            mv[idx] = np.minimum(sp.max_velocity, self.vmax[idx])
            mv = _frozen(mv)
        self._ref = Reference(self.names, _frozen(p), _frozen(v), _frozen(e), sp.goal_id, sp.seq, holding=False,
                              max_velocity=mv)
        self._last_setpoint_ns = now_ns
        self._watchdog_fired = False
        self.applied += 1
        return True

    def _commander_gone(self, now_ns: int) -> bool:
        """No set-point applied yet, or none for longer than the watchdog: another session may take over."""
        return self._last_setpoint_ns is None or now_ns - self._last_setpoint_ns > self.watchdog_ns

    def _refuse(self, source: str | None) -> bool:
        self.foreign += 1
        if source not in self._foreign_seen and len(self._foreign_seen) < 64:
            self._foreign_seen.add(source)
            self.queue_event(Fault(code=FaultCode.SETPOINT_REJECTED,
                                   message=f"set-points from session {source or 'unknown'} ignored: the hand "
                                   f"follows commander {self.commander or 'unknown'}"))
        return False

    def reference(self, now_ns: int) -> Reference | None:
        """The reference to send at ``now_ns``; switches to holding when set-points stopped."""
        ref = self._ref
        if ref is None or ref.holding or self._last_setpoint_ns is None:
            return ref
        if now_ns - self._last_setpoint_ns > self.watchdog_ns:
            # Hold the last position, stop feeding velocity forward, say so once.
            zero = _frozen(np.zeros(len(self.names)))
            self._ref = Reference(ref.names, ref.position, zero, ref.max_effort, ref.goal_id, ref.seq, holding=True)
            if not self._watchdog_fired:
                self._watchdog_fired = True
                ms = (now_ns - self._last_setpoint_ns) / 1e6
                self.queue_event(Fault(code=FaultCode.WATCHDOG, message=f"no set-point for {ms:.0f} ms; holding"))
        return self._ref

    @property
    def holding(self) -> bool:
        return self._ref is None or self._ref.holding

    # ---------------------------------------------------------------- state

    def check_sensed(self, sensed: Sensed) -> None:
        """Raise ValueError if ``sensed`` does not fit the joints (treated as a sense failure)."""
        n = len(self.names)
        for what, values in (("position", sensed.position), ("velocity", sensed.velocity), ("effort", sensed.effort)):
            if values is not None and len(values) != n:
                raise BadHal(f"sense() returned {len(values)} {what} values for {n} joints")
        for what, values in (("positions", sensed.position), ("velocities", sensed.velocity),
                             ("efforts", sensed.effort)):
            if values is not None and not all(map(math.isfinite, values)):
                # A dead encoder must become a fault, never a NaN reference for the motors, nor a state
                # that every reader refuses.
                raise BadHal(f"sense() returned non-finite {what}")
        if not all(math.isfinite(v) for reading in sensed.extra.values() for v in reading):
            raise BadHal("sense() returned non-finite values for extra joints")
        if not all(isinstance(f, Fault) for f in sensed.faults):
            raise BadHal("sense() returned faults that are not schemas.messages.Fault")

    def state(self, sensed: Sensed | None, stamp_ns: int, faults: Sequence[Fault] = ()) -> HandState:
        """The next HandState (seq increments) with this cycle's faults and any queued events.

        ``sensed`` None (the hand was never read) gives a state with no joints.
        """
        all_faults = list(faults)
        for f in self._events:
            if f not in all_faults:
                all_faults.append(f)
        self._events.clear()
        if sensed is None:
            names: list[str] = []
            pos: list[float] = []
            vel: list[float] = []
            eff: list[float] = []
            stalled: list[str] = []
            blocked_by: list[str] = []
        else:
            names = list(self.names)
            pos = [float(x) for x in sensed.position]
            vel = [] if sensed.velocity is None else [float(x) for x in sensed.velocity]
            eff = [] if sensed.effort is None else [float(x) for x in sensed.effort]
            by = dict(zip(sensed.stalled, sensed.blocked_by, strict=False)) if sensed.blocked_by else {}
            stalled = [n for n in dict.fromkeys(sensed.stalled) if n in self.index]
            blocked_by = [by.get(n, BlockedBy.UNKNOWN) for n in stalled] if by else []
            all_faults.extend(f for f in sensed.faults if f not in all_faults)
            for name, (p, v, e) in sensed.extra.items():
                if name in self.index:
                    continue
                names.append(name)
                pos.append(float(p))
                if vel:
                    vel.append(float(v))
                if eff:
                    eff.append(float(e))
        msg = HandState(
            hand=self.hand,
            seq=self.seq,
            stamp_ns=stamp_ns,
            names=names,
            position=pos,
            velocity=vel,
            effort=eff,
            faults=all_faults,
            stalled=stalled,
            blocked_by=cast(list[BlockedBy], blocked_by),  # BlockedBy values, as a HAL gives them: plain strings
            contact_force={} if sensed is None else dict(sensed.contact_force),
        )
        self.seq += 1
        return msg
