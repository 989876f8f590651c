"""A service's life: it dies with the process that started it, and it does not double a running one.

* ``python -m zee.lifecycle MODULE ARGS...`` runs ``python -m MODULE ARGS...`` as a child of a
  :class:`~zee.stack.Stack`: the kernel sends it SIGTERM when its parent dies (``PR_SET_PDEATHSIG``),
  and a thread watching a pipe from the parent does the same where that is not available; either
  way it exits within :data:`ORPHAN_GRACE_S`.
* :func:`claim` refuses to start a second HAL, commander or extractor for a hand that has one alive,
  naming it, or (``standby``) waits until it is gone.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import runpy
import signal
import subprocess
import sys
import threading
import time

import zenoh

from zee import bus
from zee.discovery import settle
from zee.errors import ZeeError

__all__ = ["ENV_PARENT_FD", "AlreadyServed", "claim", "describe_alive", "reap", "stop", "watch_parent"]

log = logging.getLogger("zee.lifecycle")

ENV_PARENT_FD = "ZEE_PARENT_FD"  # read end of a pipe whose write end only the parent holds
ORPHAN_GRACE_S = 1.5  # after its parent died, a child that did not stop on SIGTERM exits anyway
_PR_SET_PDEATHSIG = 1


class AlreadyServed(ZeeError):
    """The hand already has this service alive on the bus."""

    code = "already_served"


def _orphaned() -> None:
    """The parent is gone: stop as on SIGTERM, and for certain shortly after."""
    timer = threading.Timer(ORPHAN_GRACE_S, os._exit, args=(1,))
    timer.daemon = True
    timer.start()
    os.kill(os.getpid(), signal.SIGTERM)


def watch_parent(fd: int | None = None) -> None:
    """Make this process die with its parent: PDEATHSIG on Linux, and the parent's pipe as a fallback."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if fd is None:
        return

    def wait_for_eof() -> None:
        with contextlib.suppress(OSError):
            while os.read(fd, 1):
                pass
        _orphaned()

    threading.Thread(target=wait_for_eof, name="parent-watch", daemon=True).start()


def reap(process: subprocess.Popen[bytes] | subprocess.Popen[str], timeout: float) -> int:
    """Wait up to ``timeout`` for ``process`` to exit, SIGKILL it if it has not; its exit code."""
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait(5)


def stop(process: subprocess.Popen[bytes] | subprocess.Popen[str], sig: int = signal.SIGTERM,
         grace: float = 10.0) -> int:
    """Ask ``process`` to stop with ``sig`` (unless it has exited), SIGKILL it ``grace`` seconds later."""
    if process.poll() is None:
        process.send_signal(sig)
    return reap(process, grace)


def describe_alive(session: zenoh.Session, keys: bus.HandKeys, service: str) -> str:
    """Who the alive ``service`` of a hand is, as far as the bus tells (HALs tell their kind and session)."""
    if service == "hal":
        from zee.hal import hal_info_key, query_hal_infos

        info = query_hal_infos(session, hal_info_key(keys), timeout=0.5).get(keys.hand)
        if info is not None:
            return f"a {info.kind} HAL (Zenoh session {info.session or '?'}, {info.rate_hz:g} Hz)"
        return "a HAL"
    return f"a {service}"


def claim(session: zenoh.Session, space: bus.KeySpace, hand: str | None, service: str, *,
          standby: bool = False, where: str = "", stop: threading.Event | None = None) -> None:
    """Before declaring ``<hand>/alive/<service>`` (any hand's, if ``hand`` is None: a commander serves
    every hand): raise :class:`AlreadyServed` naming the one alive, once the mesh has settled so that a
    service on it is known; with ``standby``, wait until it is gone instead (or until ``stop`` is set)."""
    settle(session)
    key = space.hand(hand).alive(service) if hand else space.all_alive(service)
    hands = _alive_hands(session, space, key)
    # The token of one that was just killed lives on for a lease: give it that long to go.
    deadline = time.monotonic() + 1.5 * bus.DEFAULT_LEASE_MS / 1000
    while hands and not standby and time.monotonic() < deadline:
        time.sleep(0.1)
        hands = _alive_hands(session, space, key)
    if not hands:
        return
    if hand:
        subject, who = f"hand {hand}", describe_alive(session, space.hand(hand), service)
    else:
        subject, who = f"hand{'s' if len(hands) > 1 else ''} {', '.join(hands)}", f"a {service}"
    if not standby:
        place = f" on {where}" if where else ""
        raise AlreadyServed(f"{subject} already {'have' if len(hands) > 1 else 'has'} {who} alive{place} "
                            "(`zee ls` lists it): stop it first, or start this one with --standby to take "
                            "over when it stops")
    log.warning("%s: %s is alive; standing by until it stops", subject, who)
    while _alive_hands(session, space, key):
        if stop is not None and stop.wait(0.2):
            return
    log.info("%s: the other %s stopped; taking over", subject, service)


def _alive_hands(session: zenoh.Session, space: bus.KeySpace, key: str) -> list[str]:
    hands = {parts[0] for r in session.liveliness().get(key, timeout=0.5)
             if r.ok is not None and (parts := space.split(str(r.ok.key_expr))) is not None}
    return sorted(hands)


def main(argv: list[str]) -> None:
    """``python -m zee.lifecycle MODULE ARGS...``: run MODULE as ``__main__``, tied to the parent."""
    fd = os.environ.pop(ENV_PARENT_FD, None)
    watch_parent(int(fd) if fd else None)  # a parent already gone: the pipe is at EOF at once
    module, *rest = argv
    sys.argv = [module, *rest]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
