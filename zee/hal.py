"""The HAL base: a hand driver writes ``sense()`` and ``move()``, this module does the rest.

(About 450 lines: the HAL base as one piece: `Hal`, the runner that serves it and the service main's tail;
the loop's pure checks are `zee.halcore`.)

Writing a HAL::

    class MyHal(Hal):
        def sense(self) -> Sensed:
            return Sensed(position=read_encoders())
        def move(self, ref: Reference) -> None:
            send_to_motors(ref.position)

    MyHal("robot7-left", [JointLimit("j1", 0.0, 1.5, velocity=2.0, effort=1.0)]).serve()

:class:`HalRunner` owns the Zenoh side: it subscribes ``<hand>/setpoint``, runs the fixed-rate loop
(sense, apply set-points, watchdog, clamp, move, publish ``<hand>/state``) and declares the
``<hand>/alive/hal`` liveliness token. :class:`HalCore` is the Zenoh-free part (validation,
clamping, watchdog, sequencing, in :mod:`zee.halcore`) so it can be tested, and reused, directly.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import msgspec
import numpy as np
import zenoh

from schemas.messages import Fault, FaultCode, HalInfo, JointSetpoint
from zee import bus
from zee.cliargs import embedded_port, session_config_from_args
from zee.halcore import DEFAULT_RATE_HZ, DEFAULT_WATCHDOG_S, BadHal, HalCore, JointLimit, Reference, Sensed
from zee.keys import HAL_INFO
from zee.lifecycle import AlreadyServed, claim
from zee.provenance import source_of
from zee.realtime import add_rt_priority_argument, enter_realtime

__all__ = [
    "HAL_INFO_SUFFIX",
    "Hal",
    "HalCore",
    "HalRunner",
    "JointLimit",
    "LoopStats",
    "Reference",
    "Sensed",
    "add_loop_arguments",
    "hal_info_key",
    "query_hal_infos",
    "serve_from_args",
]

log = logging.getLogger("zee.hal")



HAL_INFO_SUFFIX = HAL_INFO  # kept for importers of zee.hal


def hal_info_key(keys: bus.HandKeys) -> str:
    """``<hand>/hal/info``: the queryable every HAL answers with a :class:`~schemas.messages.HalInfo`.

    A queryable rather than a second liveliness token: ``alive/hal`` stays the one presence key,
    and the description is only fetched by those who ask (``zee ls``).
    """
    return keys.hal_info


def query_hal_infos(session: zenoh.Session, key: str, timeout: float) -> dict[str, HalInfo]:
    """hand -> HalInfo of every HAL answering on ``key`` (one hand's ``hal/info``, or a pattern over
    hands). Unreadable replies are logged and skipped."""
    infos: dict[str, HalInfo] = {}
    def unreadable(sample: zenoh.Sample, why: str) -> None:
        log.warning("unreadable HAL info on %s: %s", sample.key_expr, why)

    for info, sample, replier in bus.decoded_replies(session, key, HalInfo, timeout, encoding=bus.MSGPACK,
                                                     on_garbage=unreadable):
        if info.session and replier is not None and replier != info.session:
            # Another session answering for this HAL: it would bind the commander to a stranger.
            log.warning("HAL info on %s names session %s but came from %s: ignored", sample.key_expr,
                        info.session, replier)
            continue
        infos[info.hand] = info
    return infos


class Hal(ABC):
    """Base class of every HAL. Subclasses implement :meth:`sense` and :meth:`move`.

    Both are called from the loop thread only, once per cycle, sense first. An exception in either
    becomes a fault in the published state; the loop keeps running.

    ``kind`` names the implementation in ``<hand>/hal/info`` (``"dummy"``, ``"heri"``); left empty
    it is derived from the class name (``HeriHal`` -> ``"heri"``).
    """

    kind: ClassVar[str] = ""
    # Fault codes of this HAL that mean the hand is not under control (published with fatal=True).
    fatal_faults: ClassVar[frozenset[str]] = frozenset()

    def __init__(
        self,
        hand: str,
        joints: Sequence[JointLimit],
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        watchdog_s: float = DEFAULT_WATCHDOG_S,
    ) -> None:
        if not rate_hz > 0:
            raise BadHal("rate_hz must be > 0")
        self.hand = bus.validate_hand_id(hand)
        self.joints = tuple(joints)
        self.rate_hz = float(rate_hz)
        self.watchdog_s = float(watchdog_s)

    @abstractmethod
    def sense(self) -> Sensed:
        """Read the hand: positions (and velocities, efforts, faults, stalled joints if known)."""

    @abstractmethod
    def move(self, ref: Reference) -> None:
        """Send the (already clamped) references to the actuators."""

    def open(self) -> None:  # noqa: B027 - optional hook, empty by design
        """Optional: connect to the hardware. Called in the loop thread before the first cycle."""

    def close(self) -> None:  # noqa: B027 - optional hook, empty by design
        """Optional: release the hardware. Called in the loop thread after the last cycle."""

    def declare(self, session: zenoh.Session, keys: bus.HandKeys) -> list[Any]:
        """Optional: declare HAL-specific queryables on the HAL's session (a simulator's controls).
        Returns what to ``undeclare()`` when the HAL stops."""
        return []

    @classmethod
    def kind_name(cls) -> str:
        """:attr:`kind`, or the class name without its ``Hal`` suffix, lower-cased."""
        if cls.kind:
            return cls.kind
        name = cls.__name__
        return (name[: -len("Hal")] if name.endswith("Hal") and len(name) > 3 else name).lower()

    def serve(self, config: Mapping[str, Any] | zenoh.Config | None = None, space: bus.KeySpace | None = None) -> int:
        """Run this HAL in the calling (main) thread until SIGINT/SIGTERM; returns an exit code."""
        return HalRunner(self, config=config, space=space).serve()


def add_loop_arguments(p: argparse.ArgumentParser) -> None:
    """What every HAL service's loop takes (read by :func:`serve_from_args`): ``--rt-priority``."""
    add_rt_priority_argument(p, "the HAL loop", "steady state periods on a busy machine")


def serve_from_args(hal: Hal, args: argparse.Namespace, extra_stats: Callable[[], dict[str, Any]] | None = None) -> int:
    """A HAL service's main after its HAL is built: serve ``hal`` with the session options and ``--standby`` of
    :func:`zee.cliargs.add_service_arguments` and the loop options of :func:`add_loop_arguments`; with a
    ``--stats`` option set, print the loop statistics (and ``extra_stats()``) as one JSON line on exit. Returns
    the exit code."""
    runner = HalRunner(hal, config=session_config_from_args(args), space=bus.KeySpace.from_env(),
                       embedded_port=embedded_port(args), rt_priority=args.rt_priority)
    code = runner.serve(standby=args.standby)
    if getattr(args, "stats", False):
        print(json.dumps({**dataclasses.asdict(runner.stats()), **(extra_stats() if extra_stats else {})}), flush=True)
    return code


@dataclass(frozen=True)
class LoopStats:
    """Loop timing over the last :attr:`HalRunner.window` cycles, plus lifetime counters."""

    cycles: int
    rate_hz: float  # measured over the window
    jitter_p50_us: float  # |actual period - nominal period|
    jitter_p99_us: float
    jitter_max_us: float
    work_p99_us: float  # time spent inside one cycle (sense + move + publish)
    overruns: int  # cycles that started more than one period late (the schedule was reset)
    setpoints_applied: int
    setpoints_rejected: int
    setpoints_stale: int
    setpoint_garbage: int
    clamped: int
    sense_failures: int
    move_failures: int
    setpoints_foreign: int = 0  # from another session than the commander the HAL follows


class HalRunner:
    """Runs a :class:`Hal` on Zenoh: set-point subscriber, fixed-rate loop, state, liveliness.

    Use :meth:`run` in a thread you own (it blocks until ``stop`` is set), or :meth:`start` /
    :meth:`stop` (also as a context manager) to run it in a background thread.
    """

    window = 5000  # cycles kept for timing statistics (10 s at 500 Hz)

    def __init__(
        self,
        hal: Hal,
        *,
        config: Mapping[str, Any] | zenoh.Config | None = None,
        space: bus.KeySpace | None = None,
        embedded_port: int = bus.DEFAULT_PORT,
        rt_priority: int = 0,
    ) -> None:
        self.hal = hal
        self.config = config
        self.embedded_port = embedded_port
        self.rt_priority = rt_priority  # SCHED_FIFO priority of the loop thread (zee.realtime; 0: normal)
        self.space = space or bus.KeySpace.from_env()
        self._standby: bool | None = None  # serve(): refuse (False) or wait (True) if the hand has a HAL
        self.keys = self.space.hand(hal.hand)
        self.core = HalCore(hal.hand, hal.joints, watchdog_s=hal.watchdog_s)
        self.period_ns = round(1e9 / hal.rate_hz)
        # Set-points arrive on Zenoh threads and are applied in order by the loop thread.
        self._inbox: deque[tuple[JointSetpoint, int, str | None]] = deque(maxlen=256)
        self._sub: bus.TypedSubscriber[JointSetpoint] | None = None
        self._session_id: str | None = None  # our Zenoh session's id, once open
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self._periods: deque[int] = deque(maxlen=self.window)
        self._work: deque[int] = deque(maxlen=self.window)
        self._starts: deque[int] = deque(maxlen=self.window)
        self.cycles = 0
        self.overruns = 0
        self.sense_failures = 0
        self.move_failures = 0
        self._sensed: Sensed | None = None
        self._warn = bus.LogThrottle(log, 2.0)
        self._fatal = frozenset({FaultCode.SENSE_FAILED, FaultCode.MOVE_FAILED}) | hal.fatal_faults

    # ---------------------------------------------------------------- lifecycle

    def start(self, timeout: float = 10.0) -> HalRunner:
        """Run in a background thread; returns once the HAL is live on the bus."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_thread, args=(self._stop,), name=f"hal-{self.hal.hand}",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            self.stop()
            raise RuntimeError(f"HAL {self.hal.hand} failed to start") from self._error
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> HalRunner:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def run(self, stop: threading.Event) -> None:
        """Open the session, serve until ``stop`` is set, then undeclare everything and close."""
        try:
            with bus.open_session(self.config, embedded_port=self.embedded_port) as session:
                if self._standby is not None:
                    claim(session, self.space, self.hal.hand, "hal", standby=self._standby, stop=stop)
                    if stop.is_set():
                        return
                self._serve(session, stop)
        except BaseException as e:
            self._error = e
            if not self._ready.is_set():
                self._ready.set()  # wake start(), which reports the failure
                if not isinstance(e, AlreadyServed):
                    log.exception("HAL %s failed to start", self.hal.hand)
            raise

    def serve(self, standby: bool = False) -> int:
        """Run in the calling (main) thread until SIGINT/SIGTERM; an exit code for a service's main.

        A hand that has a HAL alive already is refused (exit 2, naming it), or with ``standby`` served
        once that HAL has stopped.
        """
        stop = bus.StopEvent()
        self._standby = standby
        with bus.stop_on_signals(stop):
            try:
                self.run(stop)
            except AlreadyServed as e:
                log.error("%s", e)
                return 2
            except Exception:
                return 1  # already logged with its traceback
        return 0

    def _run_thread(self, stop: threading.Event) -> None:
        with contextlib.suppress(BaseException):  # kept in self._error; start() raises it
            self.run(stop)

    def _serve(self, session: zenoh.Session, stop: threading.Event) -> None:
        self._session_id = str(session.zid())
        self.hal.open()
        try:
            pub = bus.MsgPublisher(session, self.keys.state, express=True)  # one state per tick: send it now
            self._sub = bus.TypedSubscriber(session, self.keys.setpoint, JointSetpoint, self._on_setpoint)
            info = session.declare_queryable(hal_info_key(self.keys), self._on_info, complete=True)
            own = self.hal.declare(session, self.keys)  # before the token: alive means all of it is served
            token = bus.declare_alive(session, self.keys.alive("hal"))
            try:
                self._ready.set()
                log.info("HAL %s up: %d joints at %.0f Hz", self.hal.hand, len(self.core.names), self.hal.rate_hz)
                self._loop(pub, stop)
            finally:
                for declared in own:
                    declared.undeclare()
                token.undeclare()
                info.undeclare()
                self._sub.close()
                pub.close()
                s = self.stats()
                log.info(
                    "HAL %s stopped after %d cycles: %.1f Hz, jitter p99 %.0f us, %d overruns",
                    self.hal.hand,
                    s.cycles,
                    s.rate_hz,
                    s.jitter_p99_us,
                    s.overruns,
                )
        finally:
            self.hal.close()

    def info(self) -> HalInfo:
        """What this HAL is: the reply of ``<hand>/hal/info``."""
        return HalInfo(hand=self.hal.hand, kind=self.hal.kind_name(), rate_hz=self.hal.rate_hz,
                       joints=list(self.core.names), session=self._session_id)

    def _on_info(self, query: zenoh.Query) -> None:
        try:
            data = b"" if query.payload is None else query.payload.to_bytes()
            payload, encoding = bus.encode_payload(self.info(), bus.wire_format(query.encoding, data))
            query.reply(hal_info_key(self.keys), payload, encoding=encoding)
        except Exception:  # a failed reply must never reach Zenoh's thread
            log.exception("HAL %s: answering %s failed", self.hal.hand, hal_info_key(self.keys))

    def _on_setpoint(self, sp: JointSetpoint, sample: zenoh.Sample) -> None:
        self._inbox.append((sp, time.monotonic_ns(), source_of(sample)))

    # ---------------------------------------------------------------- loop

    def _loop(self, pub: bus.MsgPublisher, stop: threading.Event) -> None:
        enter_realtime(self.rt_priority, f"HAL {self.hal.hand} loop", log)
        period = self.period_ns
        deadline = time.monotonic_ns()
        last_start: int | None = None
        while not stop.is_set():
            start = time.monotonic_ns()
            self._cycle(pub, start)
            end = time.monotonic_ns()
            with self._lock:
                if last_start is not None:
                    self._periods.append(start - last_start)
                self._work.append(end - start)
                self._starts.append(start)
                self.cycles += 1
            last_start = start
            # Absolute deadlines: sleep overshoot does not accumulate into drift.
            deadline += period
            if end - deadline > period:
                # More than a whole period late (a GC pause, a slow move()): resynchronise instead
                # of running a burst of back-to-back cycles to catch up.
                # Counted and logged, not a fault: the hand is fine, the host was busy. A warning only
                # when it was late by half the watchdog: then set-points may stop being followed.
                self.overruns += 1
                self._warn(
                    logging.WARNING if end - deadline > self.hal.watchdog_s * 0.5e9 else logging.INFO,
                    "HAL %s overran by %.1f ms at cycle %d",
                    self.hal.hand,
                    (end - deadline) / 1e6,
                    self.cycles,
                )
                deadline = end
            elif deadline > end:
                time.sleep((deadline - end) / 1e9)

    def _cycle(self, pub: bus.MsgPublisher, now_ns: int) -> None:
        core = self.core
        faults: list[Fault] = []
        try:
            sensed = self.hal.sense()
            core.check_sensed(sensed)
            self._sensed = sensed
            core.hold_at(sensed.position)
        except Exception as e:
            self.sense_failures += 1
            # A HAL may say precisely why it could not read the hand by raising with a `fault` attribute.
            fault = getattr(e, "fault", None)
            faults.append(fault if isinstance(fault, Fault) else
                          Fault(code=FaultCode.SENSE_FAILED, message=f"{type(e).__name__}: {e}"))
            self._warn(logging.ERROR, "HAL %s: sense() failed: %r", self.hal.hand, e)
        while self._inbox:
            sp, received_ns, source = self._inbox.popleft()
            core.accept(sp, received_ns, source)
        ref = core.reference(now_ns)
        if ref is not None:
            try:
                self.hal.move(ref)
            except Exception as e:
                self.move_failures += 1
                faults.append(Fault(code=FaultCode.MOVE_FAILED, message=f"{type(e).__name__}: {e}"))
                self._warn(logging.ERROR, "HAL %s: move() failed: %r", self.hal.hand, e)
        # Publishing last good readings alongside a sense fault keeps consumers working; the
        # fault says they are stale.
        state = core.state(self._sensed, time.time_ns(), faults)
        if state.faults:
            fatal = self._fatal
            state.faults = [msgspec.structs.replace(f, fatal=True) if f.code in fatal and not f.fatal else f
                            for f in state.faults]
        try:
            pub.put(state)
        except Exception as e:
            self._warn(logging.ERROR, "HAL %s: publishing state failed: %r", self.hal.hand, e)

    # ---------------------------------------------------------------- statistics

    def stats(self) -> LoopStats:
        with self._lock:
            periods = np.array(self._periods, dtype=float)
            work = np.array(self._work, dtype=float)
            starts = list(self._starts)
            cycles = self.cycles
        jitter = np.abs(periods - self.period_ns) / 1e3
        span = (starts[-1] - starts[0]) / 1e9 if len(starts) > 1 else 0.0

        def pct(a: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q)) if a.size else math.nan

        sub = self._sub
        return LoopStats(
            cycles=cycles,
            rate_hz=(len(starts) - 1) / span if span > 0 else math.nan,
            jitter_p50_us=pct(jitter, 50),
            jitter_p99_us=pct(jitter, 99),
            jitter_max_us=float(jitter.max()) if jitter.size else math.nan,
            work_p99_us=pct(work / 1e3, 99),
            overruns=self.overruns,
            setpoints_applied=self.core.applied,
            setpoints_rejected=self.core.rejected,
            setpoints_stale=self.core.stale,
            setpoint_garbage=sub.garbage if sub is not None else 0,
            clamped=self.core.clamped,
            sense_failures=self.sense_failures,
            move_failures=self.move_failures,
            setpoints_foreign=self.core.foreign,
        )
