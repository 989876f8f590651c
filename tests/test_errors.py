"""One error root: every error zee raises on purpose is a ZeeError with a stable code, the pure cores raise it
without importing Zenoh, the transport maps it to an ErrorReply in one place and the CLI to an exit code."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import subprocess
import sys
from types import ModuleType

import msgspec
import pytest
import zenoh
from conftest import eventually

from schemas.messages import ErrorCode, ErrorReply, GoalAccepted, GraspGoal
from services.hal_heri.xbot2.errors import ServiceTimeoutError, ShortBufferError
from services.hal_heri.xbot2.state import decode_state
from zee import bus, exitcodes
from zee.errors import HandDescriptionError, LimitExceeded, RpcError, Unreachable, ZeeError
from zee.keys import InvalidHandId, validate_hand_id
from zee.model.expr import ExpressionError, compile_expression

# The cores: no transport, so they are importable, testable and reusable without Zenoh.
CORES = [
    "zee.errors",
    "zee.keys",
    "zee.exitcodes",
    "zee.model.hand",
    "zee.catalog.actions",
    "zee.halcore",
    "zee.extraction.extract",
    "zee.extraction.custom",
    "services.commander.core",
    "services.hal_heri.xbot2",  # the XBot2 wire codec: sockets only in its client and emulator
]


@pytest.mark.process  # a fresh interpreter for each
@pytest.mark.parametrize("module", CORES)
def test_cores_import_without_zenoh(module: str) -> None:
    probe = f"import sys, {module}; print(sorted(m for m in sys.modules if m.split('.')[0] == 'zenoh'))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", f"importing {module} imports {out.stdout.strip()}"


def _zee_modules() -> list[ModuleType]:
    modules = []
    for root in ("schemas", "zee", "services"):
        package = importlib.import_module(root)
        modules.append(package)
        for info in pkgutil.walk_packages(package.__path__, f"{root}."):
            modules.append(importlib.import_module(info.name))
    return modules


@pytest.mark.slow  # imports every module (MuJoCo's viewer asks glfw's version of a child process)
def test_every_error_zee_defines_has_the_one_root() -> None:
    errors = {
        obj
        for module in _zee_modules()
        for _, obj in inspect.getmembers(module, inspect.isclass)
        if issubclass(obj, BaseException) and obj.__module__ == module.__name__
    }
    assert len(errors) > 30  # the walk found them (description, wire, link, RPC errors ...)
    strays = sorted(f"{e.__module__}.{e.__qualname__}" for e in errors if not issubclass(e, ZeeError))
    assert strays == []
    for error in errors:
        assert isinstance(error.code, str) and error.code, error
        assert ErrorCode(error.reply_code) is error.reply_code, error


def test_old_names_still_catch_as_before() -> None:
    # Callers that caught the old roots keep working: ValueError, TimeoutError, bus's names.
    with pytest.raises(ValueError):
        compile_expression("__import__('os')")
    with pytest.raises(ValueError):
        validate_hand_id("a/b")
    assert bus.RpcError is RpcError and bus.InvalidHandId is InvalidHandId
    assert issubclass(ServiceTimeoutError, TimeoutError) and issubclass(ServiceTimeoutError, ZeeError)
    with pytest.raises(ZeeError) as e:
        decode_state(b"\x00" * 3)
    assert isinstance(e.value, ShortBufferError) and isinstance(e.value, ValueError)
    assert e.value.code == "xbot2_protocol"


def test_error_reply_is_the_one_mapping_to_the_wire() -> None:
    refused = bus.error_reply(RpcError(ErrorCode.UNKNOWN_ACTION, "no 'wave'"))
    assert refused == ErrorReply(code=ErrorCode.UNKNOWN_ACTION, message="no 'wave'")
    bad = bus.error_reply(HandDescriptionError("no <robot>", "hand.urdf", 3))
    assert bad == ErrorReply(code=ErrorCode.BAD_REQUEST, message="hand.urdf:3: no <robot>")
    assert bus.error_reply(LimitExceeded("too big")).code == ErrorCode.LIMIT_EXCEEDED
    assert bus.error_reply(ExpressionError("not x")).code == ErrorCode.BAD_REQUEST
    assert bus.error_reply(Unreachable("nothing")).code == ErrorCode.UNAVAILABLE
    assert bus.error_reply(ZeeError("on purpose")).code == ErrorCode.INTERNAL  # no better code known: say so
    with pytest.raises(msgspec.ValidationError) as invalid:
        msgspec.convert({"action": 3}, GraspGoal)
    assert bus.error_reply(invalid.value).code == ErrorCode.BAD_REQUEST
    crash = bus.error_reply(ZeroDivisionError("bug"))
    assert crash == ErrorReply(code=ErrorCode.INTERNAL, message="ZeroDivisionError: bug")
    long = bus.error_reply(RpcError(ErrorCode.BAD_REQUEST, "x" * 5000)).message
    assert len(long) < 500 and long.startswith("x" * bus.MAX_ERROR_MESSAGE) and long.endswith("(cut)")


def _refuse(goal: GraspGoal, _query: zenoh.Query) -> GoalAccepted:
    if goal.action == "expr":
        compile_expression(goal.elements[0])  # a core's own error, not an RpcError
    validate_hand_id(goal.elements[0])
    return GoalAccepted(goal_id="ok")


def _served(session: zenoh.Session, key: str) -> bool:
    try:
        return bus.call(session, key, GraspGoal(action="t", elements=["h1"], closure=1.0), GoalAccepted).goal_id == "ok"
    except RpcError as e:
        if e.code != ErrorCode.UNAVAILABLE:
            raise
        return False


@pytest.mark.process
@pytest.mark.process
def test_a_handlers_zee_error_arrives_as_its_code(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = bus.KeySpace().hand("h1").rpc("grasp")
    qbl = bus.declare_rpc(a, key, GraspGoal, _refuse)
    try:
        assert eventually(lambda: _served(b, key))
        with pytest.raises(RpcError) as e:
            bus.call(b, key, GraspGoal(action="t", elements=["a b"], closure=1.0), GoalAccepted)
        assert e.value.code == ErrorCode.BAD_REQUEST and "invalid hand id 'a b'" in e.value.message
        with pytest.raises(RpcError) as e:
            bus.call(b, key, GraspGoal(action="expr", elements=["x +* 2"], closure=1.0), GoalAccepted)
        assert e.value.code == ErrorCode.BAD_REQUEST and e.value.message.startswith("not an expression")
    finally:
        qbl.undeclare()


@pytest.mark.parametrize(
    ("error", "code", "line"),
    [
        (RpcError(ErrorCode.OUT_OF_RANGE, "20 mm"), exitcodes.EXIT_REFUSED, "zee: refused: out_of_range: 20 mm"),
        (RpcError(ErrorCode.TIMEOUT, "no reply"), exitcodes.EXIT_UNREACHABLE, "zee: unreachable: timeout: no reply"),
        (RpcError(ErrorCode.UNAVAILABLE), exitcodes.EXIT_UNREACHABLE, "zee: unreachable: unavailable"),
        (Unreachable("no extractor"), exitcodes.EXIT_UNREACHABLE, "zee: unreachable: no extractor"),
        (HandDescriptionError("bad", "h.urdf"), exitcodes.EXIT_USAGE, "zee: error: h.urdf: bad"),
        (InvalidHandId("bad id"), exitcodes.EXIT_USAGE, "zee: error: bad id"),
        (ServiceTimeoutError("no answer"), exitcodes.EXIT_FAILED, "zee: no answer"),
        (RuntimeError("gave up"), exitcodes.EXIT_FAILED, "zee: gave up"),
    ],
)
def test_the_cli_maps_errors_to_exit_codes_in_one_place(
    error: Exception, code: int, line: str, capsys: pytest.CaptureFixture[str]
) -> None:
    def fail() -> int:
        raise error

    assert exitcodes.run_command(fail) == code
    assert capsys.readouterr().err.strip() == line


def test_interrupt_is_130_and_a_bug_keeps_its_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted() -> int:
        raise KeyboardInterrupt

    def bug() -> int:
        raise ZeroDivisionError("bug")

    assert exitcodes.run_command(interrupted) == exitcodes.EXIT_INTERRUPTED == 130
    with pytest.raises(ZeroDivisionError):
        exitcodes.run_command(bug)
    assert capsys.readouterr().err == ""


def test_cli_main_uses_the_mapping(capsys: pytest.CaptureFixture[str]) -> None:
    from zee.cli import main

    assert main(["extract", "no-such-hand"]) == exitcodes.EXIT_USAGE
    assert capsys.readouterr().err.startswith("zee: error: 'no-such-hand' is neither a URDF file")
