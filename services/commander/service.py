"""The commander service: grasp goals in, set-point streams out, for every hand on the key space.

(About 660 lines: one class, whose discovery, control loop and goal RPCs share the hand slots and their
locking; what can be pure is `core.py` and `journal.py`.)

It learns hands from the extractor's latched `model` + `catalog`, follows HAL presence by liveliness, and
runs one `HandController` per hand. One control thread steps every hand at its HAL's rate (learnt from
``<hand>/hal/info``), on a shared time grid and in a fixed order: each hand's set-points leave at a steady
period whatever the number of hands, instead of queueing behind every other hand's state sample. States
are read by that thread in one go per tick (no callback per sample; of a hand's states waiting, only the newest
is decoded), and the hands are stepped together (`core.Stepper`). A new goal's first set-point is sent at once,
from the request.

Every goal ends: a HAL whose states stop while its token lives aborts it as "hal stale" (HAL_STALE_S), a
failure inside one hand's controller aborts that hand's goal and leaves the others alone, and a commander
restarted after a crash ends the goals its predecessor had accepted (see ``journal.py``). A loss of the HAL's
token right after this commander itself stalled (its own process or host not scheduled) is not taken for a
lost HAL until the HAL stays silent for RECOVERY_S: the links drop and come back when a process resumes.
A defect in the control loop itself ends the process (exit 1, every running goal aborted with the reason)
rather than leave the hands unticked while goals are still accepted.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from schemas import ActionCatalog, HandInfo
from schemas.catalog import ActionListing, ActionSummary, ListRequest
from schemas.messages import (
    CancelRequest,
    ErrorCode,
    GoalAccepted,
    GoalResult,
    GoalStatus,
    GraspGoal,
    HandState,
    JournalEntry,
)
from services.commander.core import HandController, Stepper, Tick
from services.commander.journal import Journal, default_path
from zee import bus
from zee.cliargs import add_service_arguments, endpoint_text, open_session_from_args, positive
from zee.hal import DEFAULT_RATE_HZ, hal_info_key, query_hal_infos
from zee.keys import CATALOG, MODEL, STATE
from zee.lifecycle import AlreadyServed, claim
from zee.provenance import Intruders, source_of
from zee.realtime import add_rt_priority_argument, enter_realtime

log = logging.getLogger("zee.commander")
RESULTS_KEPT = 1000  # finished goals whose result a late `get` can still fetch, per hand
STALE_S = 0.1  # no state for this long (and 5 periods at least): stop streaming to that hand
STALE_PERIODS = 5
FIRST_STATE_WAIT_S = 0.5  # a grasp for a hand not heard from yet, or silent, waits this long for a fresh state
# ... and up to this long while the HAL's session is asked (hal/info: three tries; a HAL that serves no hal/info
# is known not to in 1.2 s): within a client's 5 s for an answer.
LEARN_WAIT_S = 4.0
HAL_STALE_S = 2.0  # a goal whose HAL sends no state for this long (its token alive or not) is aborted
SELF_STALL_S = 0.5  # the control loop did not run for this long: this commander was stalled, not its HALs
RECOVERY_S = 2.0  # ... and a HAL token lost then counts as lost only if the HAL stays silent this long
DESCRIPTION_GRACE_S = 1.0  # a hand's extractor is up but its latched model/catalog not here yet: ask after this
DESCRIPTION_ASKS = 6  # ... then again with the wait doubled, up to 10 s, this many times in all
REPORT_INTERVAL_S = 60.0  # a hand's repeated trouble of one kind is logged at once, then once per interval
STEP = Tick()  # (by identity) a hand to step: see CommanderService._check


@dataclass
class HandSlot:
    """Everything the commander holds for one hand."""

    hand: str
    info: HandInfo | None = None
    catalog: ActionCatalog | None = None
    controller: HandController | None = None
    setpoints: bus.MsgPublisher | None = None
    alive: zenoh.LivelinessToken | None = None
    results: dict[str, GoalResult] = field(default_factory=dict)
    json_goals: set[str] = field(default_factory=set)  # goals asked in JSON: their feedback and result too
    lock: threading.Lock = field(default_factory=threading.Lock)
    period_ns: int = round(1e9 / DEFAULT_RATE_HZ)  # the HAL's loop period, once its info is known
    next_ns: int = 0  # its next tick on the monotonic clock
    link: str = ""  # the HAL's Zenoh session (hands sharing one share a link); "" while unknown
    lost_at: float | None = None  # its HAL's token vanished while this commander was recovering from a stall
    bad_states: int = 0  # states on its key that did not validate (non-finite, malformed)
    failures: int = 0  # control steps that raised
    restarted: list[GoalResult] = field(default_factory=list)  # a predecessor's goals, published once ready
    _reports: dict[str, bus.LogThrottle] = field(default_factory=dict)

    def report(self, kind: str, level: int, msg: str, *args: object) -> None:
        """Log trouble of ``kind`` once, then at most once per REPORT_INTERVAL_S (with the count suppressed)."""
        if kind not in self._reports:
            self._reports[kind] = bus.LogThrottle(log, REPORT_INTERVAL_S)
        self._reports[kind](level, msg, *args)
    # Sources (zee.provenance): states are taken only from the HAL session named in hal/info (None: not
    # learnt yet, nothing taken; "": the HAL does not say, anything taken), models and catalogs only
    # from the first extractor session, until its latched publisher's token goes away.
    hal_session: str | None = None
    learning_at: float = -1.0  # when hal/info was last asked for
    extractor: str | None = None
    extractor_bound: bool = False
    pending: dict[type, tuple[str | None, HandInfo | ActionCatalog]] = field(default_factory=dict)

    def stale(self, now: float) -> bool:
        assert self.controller is not None
        return now - self.controller.measured_at > max(STALE_S, STALE_PERIODS * self.period_ns / 1e9)


def group_by_link(slots: list[HandSlot]) -> dict[str, list[HandSlot]]:
    """Hands by the HAL process serving them (its session; the hand itself while unknown), in order of first
    appearance. Each slot's link is read once: a hal/info reply may change it meanwhile."""
    groups: dict[str, list[HandSlot]] = {}
    for slot in slots:
        groups.setdefault(slot.link or slot.hand, []).append(slot)
    return groups


class CommanderService:
    def __init__(self, session: zenoh.Session, space: bus.KeySpace | None = None,
                 default_rate_hz: float = DEFAULT_RATE_HZ, rt_priority: int = 0,
                 journal: Journal | None = None) -> None:
        self.session = session
        self.space = space or bus.KeySpace()
        self.default_period_ns = round(1e9 / default_rate_hz)
        self.rt_priority = rt_priority
        self.slots: dict[str, HandSlot] = {}
        self._slots_lock = threading.Lock()
        self._describing: set[str] = set()  # hands whose description is being fetched (_watch_description)
        self._declared: list[object] = []
        self._stop = threading.Event()
        self.halt = threading.Event()  # the process must exit (set when the control loop died, or by a signal)
        self.failure: str | None = None
        self._wake = threading.Event()  # a hand became ready: re-plan the next tick
        self._order_changed = True  # the tick order (hands grouped by link) must be recomputed
        self._by_state_key: dict[str, HandSlot] = {}  # zee/<hand>/state -> its slot, for the state reader
        self._stepper = Stepper()  # used by the control loop only
        self._rpc_keys = bus.KeyCache(session)  # each hand's rpc keys, so Zenoh routes its requests from a cache
        self.intruders = Intruders()  # states, models and catalogs refused for their source
        any_hand = self.space.all_hands
        self.journal = journal or Journal(None)
        for entry in self.journal.take_over():  # goals a crashed predecessor accepted: they end here
            slot = self.slot(entry.hand)
            result = GoalResult(entry.goal_id, time.time_ns(), GoalStatus.ABORTED, "commander restarted")
            slot.results[entry.goal_id] = result
            slot.restarted.append(result)
            log.warning("%s: goal %s was running when the previous commander stopped: aborted", entry.hand,
                        entry.goal_id)
        self._loop_beat = time.monotonic()  # when the control loop last ran
        self._doubt_until = -math.inf  # until then, a lost HAL token may be this commander's own stall
        self._unknown_garbage = bus.LogThrottle(log, REPORT_INTERVAL_S)
        # Before anything that may call back into the service (a grasp reads presence at once).
        self.presence = bus.PresenceWatcher(session, self.space, "hal", self._on_presence)
        # drained by the control loop
        self.states = bus.TypedSubscriber(session, any_hand(STATE), HandState, on_garbage=self._on_bad_state)
        self._declared += [
            bus.declare_latched_messages(session, self.space, MODEL, HandInfo, self._on_description),
            bus.declare_latched_messages(session, self.space, CATALOG, ActionCatalog, self._on_description),
            self.states,
            session.declare_queryable(self.space.all_rpc("grasp"), bus.rpc_handler(GraspGoal)(self._grasp)),
            session.declare_queryable(self.space.all_rpc("cancel"), bus.rpc_handler(CancelRequest)(self._cancel)),
            session.declare_queryable(self.space.all_rpc("list"), bus.rpc_handler(ListRequest)(self._list)),
            session.declare_queryable(self.space.all_goal_results, self._get_result),
            # The extractor's latched model publisher has a token naming its session: when it goes, so
            # does the binding of that hand's descriptions.
            session.liveliness().declare_subscriber(any_hand("model/@adv/pub/**"), self._on_publisher, history=True),
        ]
        self._loop = threading.Thread(target=self._control_loop, name="commander-loop", daemon=True)
        self._loop.start()

    # --------------------------------------------------------------------------------- hand registry

    def slot(self, hand: str) -> HandSlot:
        with self._slots_lock:
            if hand not in self.slots:
                self.slots[hand] = HandSlot(hand, period_ns=self.default_period_ns)
            return self.slots[hand]

    def _on_description(self, hand: str, message: HandInfo | ActionCatalog, source: str | None) -> None:
        """A hand's model or catalog (latched): the controller is (re)built once both are known.

        Taken only from the extractor session the hand is bound to (the first one heard); another
        session's is refused and kept aside, in case the bound extractor is found gone later.
        """
        slot = self.slot(hand)
        with slot.lock:
            if slot.extractor_bound and source != slot.extractor:
                slot.pending[type(message)] = (source, message)
                self.intruders.report(log, f"{hand}/{'model' if isinstance(message, HandInfo) else 'catalog'}",
                                      source, f"a description (the hand's extractor is session {slot.extractor})")
                return
            slot.extractor, slot.extractor_bound = source, True
            self._adopt(slot, message)

    def _on_publisher(self, sample: zenoh.Sample) -> None:
        """``<hand>/model/@adv/pub/<zid>/...`` went away: if it was the hand's extractor, unbind and
        take the description another session sent meanwhile (a restarted extractor's)."""
        parts = self.space.split(str(sample.key_expr))
        if parts is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._watch_description(parts[0])
            return
        chunks = parts[1].split("/")
        zid = chunks[3] if len(chunks) > 3 else None
        slot = self.slots.get(parts[0])
        if slot is None:
            return
        with slot.lock:
            if not slot.extractor_bound or zid != slot.extractor:
                return
            slot.extractor_bound = False
            pending, slot.pending = slot.pending, {}
            for source, message in sorted(pending.values(), key=lambda p: not isinstance(p[1], HandInfo)):
                slot.extractor, slot.extractor_bound = source, True
                self._adopt(slot, message)
        log.info("%s: extractor session %s gone", parts[0], zid)

    def _watch_description(self, hand: str) -> None:
        """A model publisher of ``hand`` appeared: make sure its model and catalog arrive.

        A latched sample is put once. Put while the route from the extractor to this session is still being
        built (a client of a router, at load 20: about 1 stack start in 6), it never comes, and the hand is
        never ready. So if they are not here after DESCRIPTION_GRACE_S, they are asked from the extractor's
        queryables, the replier's session standing for the source."""
        with self._slots_lock:
            if hand in self._describing:
                return
            self._describing.add(hand)
        threading.Thread(target=self._fetch_description, args=(hand,), name=f"describe-{hand}", daemon=True).start()

    def _fetch_description(self, hand: str) -> None:
        slot, keys, wait = self.slot(hand), self.space.hand(hand), DESCRIPTION_GRACE_S
        try:
            for _ in range(DESCRIPTION_ASKS):
                if self._stop.wait(wait):
                    return
                with slot.lock:
                    known = ((keys.model, HandInfo, slot.info), (keys.catalog, ActionCatalog, slot.catalog))
                missing: list[tuple[str, type[HandInfo | ActionCatalog]]] = [
                    (key, kind) for key, kind, value in known if value is None]
                if not missing:
                    return
                log.info("%s: no latched %s yet: asking the extractor", hand, " nor ".join(k for k, _ in missing))
                for key, kind in missing:
                    for message, _sample, replier in bus.decoded_replies(self.session, key, kind, 1.0,
                                                                         on_garbage=self._garbage_reply):
                        self._on_description(hand, message, replier)
                wait = min(2 * wait, 10.0)
        finally:
            with self._slots_lock:
                self._describing.discard(hand)

    @staticmethod
    def _garbage_reply(sample: zenoh.Sample, why: str) -> None:
        log.warning("garbage in reply on %s: %s", sample.key_expr, why)

    def _adopt(self, slot: HandSlot, message: HandInfo | ActionCatalog) -> None:
        """Take a model or catalog from the bound extractor (``slot.lock`` held)."""
        if isinstance(message, HandInfo):
            if message == slot.info and slot.controller is not None:
                return  # the same model again (a restarted extractor): the running goal goes on
            slot.info = message
        else:
            slot.catalog = message
        if slot.info is None or slot.catalog is None:
            return
        if slot.controller is None or isinstance(message, HandInfo):
            replaced = slot.controller.abort("hand model changed", time.monotonic()) if slot.controller else None
            if replaced is not None:  # its goal ends here, not silently with the old controller
                self._publish_result(slot, replaced)
            slot.controller = HandController(slot.info, slot.catalog)
            keys = self.space.hand(slot.hand)
            slot.setpoints = slot.setpoints or bus.MsgPublisher(self.session, keys.setpoint)
            slot.alive = slot.alive or bus.declare_alive(self.session, keys.alive("commander"))
            self._by_state_key[keys.state] = slot
            for name in ("grasp", "cancel", "list"):
                self._rpc_keys.see(keys.rpc(name))
            log.info("%s: ready with %d actions", slot.hand, len(slot.catalog.actions))
            for result in slot.restarted:
                self._publish_result(slot, result)
            slot.restarted.clear()
            self._order_changed = True
            self._wake.set()
        else:
            slot.controller.update_catalog(slot.catalog)

    def _on_presence(self, hand: str, alive: bool) -> None:
        log.info("%s: HAL %s", hand, "alive" if alive else "lost")
        slot = self.slot(hand)
        if alive:  # ask its rate away from the Zenoh thread that delivered the token
            slot.lost_at = None
            self._relearn(slot, at_most_every_s=0.0)
            return
        now = time.monotonic()
        with slot.lock:
            if now - self._loop_beat > SELF_STALL_S or now < self._doubt_until:
                # This commander was not running a moment ago: its links dropped, not necessarily the HAL.
                log.warning("%s: HAL token lost just after this commander stalled: lost if silent for %g s",
                            hand, RECOVERY_S)
                slot.lost_at = now
                return
            slot.hal_session = None  # its successor may be another session
            result = slot.controller.hal_lost(now) if slot.controller else None
            if result is not None:
                self._publish_result(slot, result)

    def _relearn(self, slot: HandSlot, at_most_every_s: float = 1.0) -> None:
        """Ask the hand's ``hal/info`` on a thread of its own, unless it was asked less than
        ``at_most_every_s`` ago (a state from an unknown session may mean that the HAL restarted)."""
        now = time.monotonic()
        with slot.lock:
            if slot.learning_at >= 0 and now - slot.learning_at < at_most_every_s:
                return
            slot.learning_at = now
        threading.Thread(target=self._learn_hal, args=(slot.hand,), name=f"hal-info-{slot.hand}", daemon=True).start()

    def _learn_hal(self, hand: str) -> None:
        """Tick the hand at its HAL's own rate, batched with the hands its HAL process serves, and take
        its states from the HAL session only (``hal/info``).

        A HAL that does not answer is ticked at the default rate, its set-points each sent on their own,
        and its states are taken from any session.
        """
        key = hal_info_key(self.space.hand(hand))
        slot = self.slot(hand)
        for attempt in range(3):
            info = query_hal_infos(self.session, key, timeout=1.0).get(hand)
            if info is not None:
                with slot.lock:
                    slot.period_ns = round(1e9 / info.rate_hz)
                    slot.link = info.session or ""
                    slot.hal_session = info.session or ""
                    self._order_changed = True
                log.info("%s: %s HAL at %g Hz (session %s)", hand, info.kind, info.rate_hz, info.session)
                self._wake.set()
                return
            if self._stop.wait(0.2 * (attempt + 1)):
                return
        with slot.lock:
            slot.hal_session = ""
        log.warning("%s: the HAL does not tell its rate nor its session: ticking at %g Hz, states taken from "
                    "any session", hand, 1e9 / self.default_period_ns)

    # ------------------------------------------------------------------------------------ control loop

    def _tick_order(self) -> list[HandSlot]:
        """The ready hands, those of one HAL process together (in the order they became known)."""
        slots = [s for s in list(self.slots.values()) if s.controller is not None]
        by_link = group_by_link(slots)
        log.info("ticking %d hands served by %d HAL processes", len(slots), len(by_link))
        return [slot for group in by_link.values() for slot in group]

    def _control_loop(self) -> None:
        """When a tick is due: read the states that came, then step every due hand in a fixed order.

        Ticks sit on a grid of each hand's period on the monotonic clock, so hands of one rate share
        their ticks; a tick that is late by more than a period is skipped, not caught up. The set-points
        of the hands one HAL process serves go out as one batch, flushed by the last of them. (Reading
        the states after sending would steady the send time a little, but a motion would then start
        from a pose one period old: a hand holding an object was seen pulled back into a stall.)
        """
        enter_realtime(self.rt_priority, "control loop", log)
        try:
            self._tick_until_stopped()
        except Exception as exc:  # a defect: hands must not go unticked while goals are still accepted
            log.critical("the control loop failed, the commander stops", exc_info=True)
            self.failure = f"control loop failed ({type(exc).__name__}: {exc})"
            self.halt.set()

    def _tick_until_stopped(self) -> None:
        slots: list[HandSlot] = []
        while not self._stop.is_set():
            self._beat()
            if self._order_changed:
                self._order_changed = False
                slots = self._tick_order()
            if not slots:
                self._wake.wait(0.05)
                self._wake.clear()
                continue
            now_ns = time.monotonic_ns()
            for slot in slots:
                if slot.next_ns % slot.period_ns or slot.next_ns < now_ns - slot.period_ns:
                    # New, its rate changed, or it fell behind: back on its grid, missed ticks skipped.
                    slot.next_ns = -(-now_ns // slot.period_ns) * slot.period_ns
            due_ns = min(s.next_ns for s in slots)
            if due_ns > now_ns:
                self._wake.wait((due_ns - now_ns) / 1e9)
                self._wake.clear()
                continue
            due = [s for s in slots if s.next_ns <= now_ns]
            for slot in due:
                slot.next_ns += slot.period_ns
            self.states.drain_latest(self._observe)
            # Beat again: a stall since the loop's top (a SIGSTOP there, say) must not pass for silent HALs.
            ticks = self._step(due, self._beat())
            links = [slot.link for slot, _ in ticks]  # read once: hal/info may change one meanwhile
            for k, (slot, tick) in enumerate(ticks):
                last_of_link = k + 1 == len(ticks) or not links[k] or links[k + 1] != links[k]
                with slot.lock:
                    self._emit(slot, tick, flush=last_of_link)

    def _beat(self) -> float:
        """The control loop's heartbeat: now, after noting whether this process was stalled since the last beat
        (then HALs that seem silent are given RECOVERY_S before they count as stale or lost)."""
        beat = time.monotonic()
        if beat - self._loop_beat > SELF_STALL_S:
            log.warning("control loop stalled for %.1f s (this process or host was not scheduled)",
                        beat - self._loop_beat)
            self._doubt_until = beat + RECOVERY_S
        self._loop_beat = beat
        return beat

    def _observe(self, state: HandState, sample: zenoh.Sample) -> None:
        slot = self._by_state_key.get(str(sample.key_expr))
        if slot is None or slot.controller is None:
            return
        source = source_of(sample)
        if source != slot.hal_session and slot.hal_session != "":
            if slot.hal_session is not None:
                self.intruders.report(log, f"{slot.hand}/state", source,
                                      f"a state (the hand's HAL is session {slot.hal_session})")
            self._relearn(slot)  # a HAL not learnt yet, or restarted: hal/info tells
            return
        with slot.lock:
            slot.controller.observe(state, time.monotonic())

    def _step(self, due: list[HandSlot], now: float) -> list[tuple[HandSlot, Tick]]:
        """The due hands' ticks, in their order, but for those with nothing to send (no HAL, its states
        stopped). The hands are stepped together (`Stepper`), each under its lock."""
        ticks: list[Tick | Exception | None] = []
        stepped: list[int] = []  # the hands the stepper steps
        for slot in due:
            slot.lock.acquire()
        try:
            for slot in due:
                tick: Tick | Exception | None
                try:
                    tick = self._check(slot, now)
                except Exception as e:
                    tick = e
                if tick is STEP:
                    stepped.append(len(ticks))
                ticks.append(tick)
            controllers = [c for k in stepped if (c := due[k].controller) is not None]
            # Right after this commander stalled, its set-points may not reach the HAL yet: no stall verdicts.
            for k, tick in zip(stepped, self._stepper.step(controllers, now, judge=now >= self._doubt_until),
                               strict=True):
                ticks[k] = tick
        finally:
            for slot in due:
                slot.lock.release()
        out = []
        for slot, tick in zip(due, ticks, strict=True):
            if isinstance(tick, Exception):  # one hand's failure must not stop the others' streams
                tick = self._failed(slot, tick, now)
            if tick is not None and (tick.setpoint is not None or tick.feedback is not None or tick.results):
                out.append((slot, tick))
        return out

    def _check(self, slot: HandSlot, now: float) -> Tick | None:
        """Before a hand is stepped (``slot.lock`` held): STEP, or the tick it gets instead (None: nothing
        to send, no HAL or its states stopped)."""
        controller = slot.controller
        if controller is None:
            return None
        if slot.lost_at is not None and now - slot.lost_at > RECOVERY_S:
            slot.lost_at = None
            if not self.presence.is_alive(slot.hand):
                slot.hal_session = None  # its successor may be another session
                lost = controller.hal_lost(now)
                return Tick(results=[lost]) if lost is not None else None
        if slot.stale(now):
            silent = now - controller.measured_at
            if controller.goal is None or silent <= HAL_STALE_S or now < self._doubt_until:
                return None
            why = f"hal stale: no state for {silent:.1f} s" if self.presence.is_alive(slot.hand) else "hal lost"
            stale = controller.abort(why, now)
            return Tick(results=[stale]) if stale is not None else None
        return STEP

    def _failed(self, slot: HandSlot, error: Exception, now: float) -> Tick | None:
        """A hand's step raised: end its goal with the reason, re-read the hand from its next state."""
        slot.failures += 1
        if slot.failures == 1:
            log.exception("%s: control step failed; its goal is aborted", slot.hand)
        else:
            slot.report("step", logging.ERROR, "%s: control step failed again (%d times): %r", slot.hand,
                        slot.failures, error)
        reason = f"internal error: {type(error).__name__}: {error}"[:300]
        with slot.lock:
            controller = slot.controller
            if controller is None:
                return None
            goal = controller.goal
            try:
                result = controller.abort(reason, now)
            except Exception:  # the controller cannot even say where the hand is: end the goal bare
                controller.goal, controller.reference = None, None
                result = GoalResult(goal.goal_id, time.time_ns(), GoalStatus.ABORTED, reason) if goal else None
        return Tick(results=[result]) if result is not None else None

    def _on_bad_state(self, sample: zenoh.Sample, why: str) -> None:
        """A state that does not validate (NaN, garbage) changes nothing; each hand's is reported once."""
        parts = self.space.split(str(sample.key_expr))
        slot = self.slots.get(parts[0]) if parts else None
        if slot is None:  # not a hand this commander knows: no slot is made for it
            self._unknown_garbage(logging.WARNING, "refusing a state on %s: %s", sample.key_expr, why[:200])
            return
        slot.bad_states += 1
        slot.report("bad_state", logging.WARNING, "%s: refusing states that do not validate (%d so far): %s",
                    slot.hand, slot.bad_states, why[:200])

    def _emit(self, slot: HandSlot, tick: Tick, flush: bool = True) -> None:
        if tick.setpoint is not None and slot.setpoints is not None:
            slot.setpoints.put(tick.setpoint, flush=flush)
        if tick.feedback is not None:
            key = self.space.hand(slot.hand).goal_feedback(tick.feedback.goal_id)
            payload, encoding = bus.encode_payload(tick.feedback, self._format(slot, tick.feedback.goal_id))
            self.session.put(key, payload, encoding=encoding)
        for result in tick.results:
            self._publish_result(slot, result)

    def _publish_result(self, slot: HandSlot, result: GoalResult) -> None:
        self.journal.remove(result.goal_id)
        slot.results[result.goal_id] = result
        while len(slot.results) > RESULTS_KEPT:
            slot.results.pop(next(iter(slot.results)))
        fmt = self._format(slot, result.goal_id)
        slot.json_goals.discard(result.goal_id)
        self._publish_record(self.space.hand(slot.hand).goal_result(result.goal_id), result, fmt)
        log.info("%s: goal %s %s %s", slot.hand, result.goal_id, result.status.value, result.reason)

    def _publish_record(self, key: str, msg: GraspGoal | GoalResult, fmt: bus.WireFormat) -> None:
        """A goal's request or result: what a log of the goal must hold. Above the state and set-point streams,
        which a receiver too slow for them loses samples of (DROP congestion control), and never dropped itself
        (BLOCK: one small sample on a queue of its own priority). Under two CPU hogs a recorder lost a request
        sent with the defaults, and the replay of its log then lacked that goal."""
        payload, encoding = bus.encode_payload(msg, fmt)
        self.session.put(key, payload, encoding=encoding, priority=zenoh.Priority.DATA_HIGH,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    @staticmethod
    def _format(slot: HandSlot, goal_id: str) -> bus.WireFormat:
        return "json" if goal_id in slot.json_goals else "msgpack"

    # -------------------------------------------------------------------------------------- rpcs

    def _hand_of(self, query: zenoh.Query) -> HandSlot:
        parts = self.space.split(str(query.key_expr))
        slot = self.slots.get(parts[0]) if parts else None
        if slot is None or slot.controller is None:
            known = ", ".join(sorted(h for h, s in self.slots.items() if s.controller)) or "none"
            raise bus.RpcError(ErrorCode.UNKNOWN_HAND, f"no hand '{parts[0] if parts else query.key_expr}' "
                                                       f"(known: {known})")
        return slot

    def _grasp(self, goal: GraspGoal, query: zenoh.Query) -> GoalAccepted:
        # A goal asked in JSON has its request, feedback and result published in JSON too.
        fmt = bus.wire_format(query.encoding, b"" if query.payload is None else query.payload.to_bytes())
        slot = self._hand_of(query)
        assert slot.controller is not None
        self._await_fresh_state(slot)
        # A HAL whose states flow is alive, even if news of its liveliness token is still on its way.
        if not self.presence.is_alive(slot.hand) and slot.stale(time.monotonic()):
            raise bus.RpcError(ErrorCode.NO_HAL, f"no HAL is alive for hand {slot.hand}")
        with slot.lock:
            setpoints = slot.setpoints
            assert setpoints is not None
            accepted, tick = slot.controller.start(goal, time.monotonic(),
                                                   send=lambda setpoint: setpoints.put(setpoint, flush=True))
            if fmt == "json":
                slot.json_goals.add(accepted.goal_id)
            self._emit(slot, tick)
            if slot.controller.goal is accepted:  # (not when it ended at once)
                self.journal.add(JournalEntry(slot.hand, accepted.goal_id, time.time_ns()))
        self._publish_record(self.space.hand(slot.hand).goal_request(accepted.goal_id), goal, fmt)
        return GoalAccepted(accepted.goal_id)

    def _await_fresh_state(self, slot: HandSlot) -> None:
        """If no state came yet from the hand's HAL, or its states stopped: read them now, and wait a little
        for a fresh one (FIRST_STATE_WAIT_S; up to LEARN_WAIT_S while the HAL's session is still being learnt).

        Just after this commander or the HAL (re)started, the client may have news of the HAL before this
        commander: its token and its first states may still be on their way here, or the HAL may still be
        learning of the state subscription. A goal sent then would otherwise be refused with no_hal.
        """
        assert slot.controller is not None
        start = time.monotonic()
        deadline = start + FIRST_STATE_WAIT_S
        while True:
            self.states.drain_latest(self._observe)
            now = time.monotonic()
            if slot.controller.measured is not None and not slot.stale(now):
                return
            # Its states are taken once hal/info has named the HAL's session (or not answered): while that is
            # asked, for a live HAL or for states from a session not known yet, its answer is waited for too.
            asking = slot.hal_session is None and (self.presence.is_alive(slot.hand)
                                                   or 0 <= now - slot.learning_at < LEARN_WAIT_S)
            if asking:
                deadline = min(max(deadline, now + FIRST_STATE_WAIT_S), start + LEARN_WAIT_S)
            if now >= deadline:
                return
            time.sleep(0.005)

    def _cancel(self, request: CancelRequest, query: zenoh.Query) -> GoalResult:
        slot = self._hand_of(query)
        with slot.lock:
            assert slot.controller is not None
            result = slot.controller.cancel(request.goal_id, time.monotonic())
            self._publish_result(slot, result)
        return result

    def _list(self, _request: ListRequest, query: zenoh.Query) -> ActionListing:
        slot = self._hand_of(query)
        assert slot.catalog is not None
        return ActionListing(slot.hand, [ActionSummary.of(a) for a in slot.catalog.actions])

    def _get_result(self, query: zenoh.Query) -> None:
        try:  # in the encoding the query asks for (msgpack unless it says or sends JSON)
            fmt = bus.wire_format(query.encoding, b"" if query.payload is None else query.payload.to_bytes())
            fmt = fmt if query.encoding is not None or query.payload is not None else "msgpack"
            for slot in list(self.slots.values()):
                for goal_id, result in list(slot.results.items()):
                    key = self.space.hand(slot.hand).goal_result(goal_id)
                    if zenoh.KeyExpr(key).intersects(query.key_expr):
                        payload, encoding = bus.encode_payload(result, fmt)
                        query.reply(key, payload, encoding=encoding)
        except Exception:
            log.exception("serving results failed")

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._loop.join(timeout=2.0)
        for slot in list(self.slots.values()):  # a clean stop ends its goals itself
            with slot.lock:
                reason = self.failure or "commander stopped"
                result = slot.controller.abort(reason, time.monotonic()) if slot.controller else None
                if result is not None:
                    self._publish_result(slot, result)
        self.presence.close()
        for slot in self.slots.values():
            if slot.alive is not None:
                slot.alive.undeclare()
            if slot.setpoints is not None:
                slot.setpoints.close()
        self._rpc_keys.close()
        self.journal.close()
        for item in self._declared:
            if isinstance(item, bus.TypedSubscriber):
                item.close()
            else:
                item.undeclare()  # type: ignore[attr-defined]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zee-commander",
        description="Execute grasp goals for every hand whose model and catalog are on the key space. "
        "Set-points stream to each hand at its HAL's rate (from <hand>/hal/info).",
    )
    parser.add_argument("--default-rate", type=positive, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"rate for HALs that do not publish their info (default {DEFAULT_RATE_HZ:g})")
    add_rt_priority_argument(parser, "the control loop", "steady set-point periods on a busy machine")
    parser.add_argument("--journal", type=Path, metavar="PATH",
                        help="the file of running goals, so that a restarted commander ends them (default: "
                        "commander-<root>-<mesh>.json in $ZEE_STATE_DIR, $XDG_STATE_HOME/zee or ~/.local/state/zee)")
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s commander %(levelname)s %(message)s")
    with open_session_from_args(args) as session:
        space = bus.KeySpace.from_env()
        try:
            with bus.stop_on_signals() as stop:
                claim(session, space, None, "commander", standby=args.standby, where=endpoint_text(args), stop=stop)
        except AlreadyServed as exc:
            log.error("%s", exc)
            return 2
        if stop.is_set():
            return 0
        journal = Journal(args.journal or default_path(space.base))
        service = CommanderService(session, space, args.default_rate, args.rt_priority, journal)
        try:
            bus.run_until_signal(service.halt)
        finally:
            service.close()
    return 1 if service.failure else 0


if __name__ == "__main__":
    raise SystemExit(main())
