"""Exit codes of every zee command (a contract: listed in `zee --help` and the README), and the one place
where an error becomes one."""

from __future__ import annotations

import sys
from collections.abc import Callable

import msgspec

from schemas.messages import ErrorCode
from zee.errors import RpcError, Unreachable, ZeeError

__all__ = [
    "EXIT_CODES",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_UNREACHABLE",
    "EXIT_USAGE",
    "UNREACHABLE_CODES",
    "exit_code",
    "run_command",
]

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran and the answer is no: a goal that did not succeed, a service not alive
EXIT_USAGE = 2  # bad arguments or input, refused before anything was sent
EXIT_REFUSED = 3  # the service answered and said no (a typed reason: unknown_action, out_of_range, ...)
EXIT_UNREACHABLE = 4  # nothing answered: no such service on the bus, or no reply in time
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports SIGINT
EXIT_CODES = """exit codes:
  0  done (a goal succeeded or holds an object)
  1  the answer is no: a goal that did not succeed, a service not alive, no such action
  2  bad arguments or input (nothing was sent)
  3  refused by the service, with a typed reason (unknown_action, out_of_range, exists, ...)
  4  unreachable: nothing serves the hand on the bus (is `zee up` running?), or no reply in time
130  interrupted (Ctrl-C)"""

UNREACHABLE_CODES = frozenset({ErrorCode.TIMEOUT, ErrorCode.UNAVAILABLE})  # sent by the client, not a service


def exit_code(exc: BaseException) -> tuple[int, str] | None:
    """The exit code of an error a command reports, and the word its message starts with; None for an error
    zee did not raise on purpose (a bug: its traceback is the report)."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, ""
    if isinstance(exc, Unreachable) or (isinstance(exc, RpcError) and exc.code in UNREACHABLE_CODES):
        return EXIT_UNREACHABLE, "unreachable: "
    if isinstance(exc, RpcError):
        return EXIT_REFUSED, "refused: "
    if isinstance(exc, TimeoutError | RuntimeError):  # before ZeeError: a protocol time-out is a "no", not bad input
        return EXIT_FAILED, ""
    if isinstance(exc, ZeeError | msgspec.ValidationError):
        return EXIT_USAGE, "error: "
    return None


def run_command(run: Callable[[], int], prog: str = "zee") -> int:
    """``run()``'s exit code, or the one of the error it raised, after one line on stderr naming it."""
    try:
        return int(run())
    except (Exception, KeyboardInterrupt) as exc:
        known = exit_code(exc)
        if known is None:
            raise
        code, label = known
        if code != EXIT_INTERRUPTED:
            print(f"{prog}: {label}{exc}", file=sys.stderr)
        return code
