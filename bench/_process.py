"""Stopping a `zee up` (or any zee command) a bench started, as a user would: Ctrl-C, then a kill if it hangs."""

from __future__ import annotations

import signal
import subprocess


def interrupt(process: subprocess.Popen[bytes] | subprocess.Popen[str], grace_s: float = 20.0) -> None:
    """SIGINT, wait up to ``grace_s`` for the clean stop, then SIGKILL."""
    process.send_signal(signal.SIGINT)
    try:
        process.wait(grace_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(5)
