"""Commanding a hand from Python: send a grasp goal, follow its feedback, get its result."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TypeVar

import msgspec
import zenoh

from schemas.catalog import ActionListing, ListRequest
from schemas.messages import CancelRequest, ErrorCode, GoalAccepted, GoalFeedback, GoalResult, GraspGoal
from zee import bus
from zee.cliargs import endpoint_text
from zee.discovery import need

T = TypeVar("T")


class HandClient:
    """Goals for one hand. Results and feedback are collected from the moment the client exists, so a
    goal that finishes before its acceptance reply is processed is not missed.

    Before its first request it waits (within that request's timeout) for the hand's commander: its
    liveliness token and its queryable; if they do not appear it raises
    :class:`~zee.discovery.Unreachable` saying so, with ``where`` (the endpoint it looked at).
    """

    def __init__(self, session: zenoh.Session, hand: str, space: bus.KeySpace | None = None, *,
                 where: str | None = None) -> None:
        self.session = session
        self.keys = (space or bus.KeySpace()).hand(hand)
        self.hand = hand
        self.where = where if where is not None else endpoint_text()
        self._reached = False
        self._results: dict[str, GoalResult] = {}
        self._feedback: dict[str, Callable[[GoalFeedback], None]] = {}
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(self.keys.goals, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            if key.endswith("/result"):
                result = bus.decode_payload(sample.payload.to_bytes(), GoalResult, sample.encoding)
                with self._cond:
                    self._results[result.goal_id] = result
                    self._cond.notify_all()
            elif key.endswith("/feedback"):
                feedback = bus.decode_payload(sample.payload.to_bytes(), GoalFeedback, sample.encoding)
                callback = self._feedback.get(feedback.goal_id)
                if callback is not None:
                    callback(feedback)
        except (msgspec.DecodeError, msgspec.ValidationError):
            pass  # not ours to judge: the recorder keeps garbage, a client ignores it

    def send(self, goal: GraspGoal, on_feedback: Callable[[GoalFeedback], None] | None = None,
             timeout: float = 5.0) -> str:
        """Send a goal; returns its id once accepted, raises RpcError with the typed reason if rejected."""
        accepted = self._call("grasp", goal, GoalAccepted, timeout)
        if on_feedback is not None:
            self._feedback[accepted.goal_id] = on_feedback
        return accepted.goal_id

    def wait(self, goal_id: str, timeout: float) -> GoalResult | None:
        with self._cond:
            self._cond.wait_for(lambda: goal_id in self._results, timeout)
            self._feedback.pop(goal_id, None)
            result = self._results.get(goal_id)
        return result if result is not None else self._fetch(goal_id)

    def _fetch(self, goal_id: str) -> GoalResult | None:
        """Ask the commander for a result the stream did not bring (a sample lost on a busy host)."""
        for result, _sample, _replier in bus.decoded_replies(self.session, self.keys.goal_result(goal_id),
                                                             GoalResult, 1.0):
            return result
        return None

    def grasp(self, goal: GraspGoal, timeout: float = 60.0,
              on_feedback: Callable[[GoalFeedback], None] | None = None) -> GoalResult | None:
        """Send a goal and wait for its result (None if none came within `timeout`)."""
        return self.wait(self.send(goal, on_feedback), timeout)

    def cancel(self, goal_id: str | None = None, timeout: float = 5.0) -> GoalResult:
        return self._call("cancel", CancelRequest(goal_id), GoalResult, timeout)

    def actions(self, timeout: float = 5.0) -> ActionListing:
        return self._call("list", ListRequest(), ActionListing, timeout)

    def _call(self, rpc: str, request: object, reply_type: type[T], timeout: float = 5.0) -> T:
        """`bus.call` once the commander is reachable; retried while nothing serves the key, within
        ``timeout`` (the commander may be restarting)."""
        deadline = time.monotonic() + timeout
        if not self._reached:
            need(self.session, f"commander for {self.hand}", timeout, self.where,
                 alive=self.keys.alive("commander"), served=self.keys.rpc(rpc))
            self._reached = True
        while True:
            left = max(deadline - time.monotonic(), 0.05)
            try:
                return bus.call(self.session, self.keys.rpc(rpc), request, reply_type, left)
            except bus.RpcError as exc:
                if exc.code != ErrorCode.UNAVAILABLE or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> HandClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
