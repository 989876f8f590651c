"""Real-time scheduling for control-loop threads (Linux).

A 500 Hz loop sharing a small machine with other busy processes is preempted by them at random:
its period then jitters by as much as the scheduler's time slice. Under ``SCHED_FIFO`` the loop
thread runs as soon as it wakes, ahead of every normal thread, and without the 50 µs timer slack of
normal threads. Linux keeps 5 % of every second for normal threads (``sched_rt_runtime_us``), so
even a loop that never sleeps cannot lock the machine up.

Asking needs root or ``CAP_SYS_NICE`` (in a container: ``cap_add: [SYS_NICE]``); without it the
loop runs at normal priority and says why.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading

from zee.cliargs import integer_between

__all__ = ["MAX_PRIORITY", "add_rt_priority_argument", "enter_realtime", "make_realtime", "realtime_refused",
           "rt_priority"]

MAX_PRIORITY = 99


def make_realtime(priority: int) -> str | None:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1–99); 0 does nothing.

    Returns None when done (or not asked), else why it could not be done: the caller logs that
    and goes on at normal priority.
    """
    if priority == 0:
        return None
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"a real-time priority is 1 to {MAX_PRIORITY}, not {priority}")
    if not hasattr(os, "sched_setscheduler"):
        return "this platform has no SCHED_FIFO"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0: the calling thread
    except PermissionError:
        return "not permitted (needs root or CAP_SYS_NICE)"
    except OSError as e:
        return str(e)
    return None


def realtime_refused(priority: int) -> str | None:
    """Why a thread here could not run under ``SCHED_FIFO`` at ``priority``, or None: asked by a thread of its own,
    which then ends, so the caller's scheduling is left as it is."""
    answer: list[str | None] = []
    probe = threading.Thread(target=lambda: answer.append(make_realtime(priority)))
    probe.start()
    probe.join()
    return answer[0]


def enter_realtime(priority: int, loop: str, log: logging.Logger) -> None:
    """:func:`make_realtime` for the calling thread, the ``loop`` named in the log line saying how it runs."""
    why_not = make_realtime(priority)
    if priority:
        log.info("%s: %s", loop, f"normal priority, SCHED_FIFO {why_not}" if why_not
                 else f"SCHED_FIFO priority {priority}")


rt_priority = integer_between(0, MAX_PRIORITY, "a real-time priority (0: off)")  # a --rt-priority option's type


def add_rt_priority_argument(p: argparse.ArgumentParser, loop: str, why: str) -> None:
    """The ``--rt-priority N`` option of a service with a periodic ``loop`` (e.g. "the control loop")."""
    p.add_argument("--rt-priority", type=rt_priority, default=0, metavar="N",
                   help=f"run {loop} under SCHED_FIFO at priority N (1-99; needs root or CAP_SYS_NICE): {why} "
                   "(default 0: off)")
