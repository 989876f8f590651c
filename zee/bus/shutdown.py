"""Shutdown on SIGINT/SIGTERM: an event a service's loop waits on, and a second signal that forces exit."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from types import FrameType

log = logging.getLogger("zee.bus")

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopEvent(threading.Event):
    """An Event that remembers which signal set it (None if set by code)."""

    signum: int | None = None


@contextmanager
def stop_on_signals(
    stop: threading.Event | None = None, signals: Sequence[signal.Signals] = _STOP_SIGNALS
) -> Iterator[threading.Event]:
    """Set ``stop`` (a new :class:`StopEvent` if None) on SIGINT/SIGTERM while inside the block.

    A second signal restores the previous handler and re-raises, so a stuck shutdown can still be
    forced with another Ctrl-C. Outside the main thread signals cannot be caught; the event is
    then only set by the caller.
    """
    event = stop if stop is not None else StopEvent()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum: int, _frame: FrameType | None) -> None:
        if event.is_set():
            for s, h in previous.items():
                signal.signal(s, h)
            signal.raise_signal(signum)
            return
        log.info("received %s, stopping", signal.Signals(signum).name)
        if isinstance(event, StopEvent):
            event.signum = signum
        event.set()

    for s in signals:
        signal.signal(s, handler)
    try:
        yield event
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_until_signal(
    stop: threading.Event | None = None, signals: Sequence[signal.Signals] = _STOP_SIGNALS
) -> int | None:
    """Block until SIGINT/SIGTERM (returns its number) or until ``stop`` is set (returns None).

    A signal that arrives before this call is lost unless the caller already holds
    :func:`stop_on_signals` and passes its event here.
    """
    event = stop if stop is not None else StopEvent()
    with stop_on_signals(event, signals):
        # A bounded wait keeps the main thread responsive to signals on every platform.
        while not event.wait(0.2):
            pass
    return event.signum if isinstance(event, StopEvent) else None
