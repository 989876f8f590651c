"""zee.realtime: SCHED_FIFO for control-loop threads, and its CLI option."""

from __future__ import annotations

import argparse
import importlib
import os
import threading

import pytest
from conftest import eventually

from services.commander.service import build_parser
from services.hal_dummy.service import DummyHal
from zee import bus
from zee.hal import HalRunner, Sensed
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.realtime import make_realtime, realtime_refused, rt_priority


def test_priority_zero_asks_nothing_and_out_of_range_is_refused() -> None:
    assert make_realtime(0) is None
    for bad in (-1, 100):
        with pytest.raises(ValueError, match="1 to 99"):
            make_realtime(bad)


def test_a_thread_runs_under_sched_fifo_or_says_why_not() -> None:
    seen: list[tuple[str | None, int]] = []

    def loop() -> None:
        why_not = make_realtime(5)
        seen.append((why_not, os.sched_getscheduler(0)))

    thread = threading.Thread(target=loop)
    thread.start()
    thread.join()
    (why_not, policy), = seen
    if why_not is None:
        assert policy == os.SCHED_FIFO
    else:  # an unprivileged run: the thread stays at normal priority, and the reason names the need
        assert policy == os.SCHED_OTHER and "CAP_SYS_NICE" in why_not
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only that thread changed
    assert realtime_refused(5) == why_not  # the same answer, asked without changing the caller
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.parametrize("text", ["-1", "100", "ten", "1.5"])
def test_the_commanders_rt_priority_option_is_checked(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        rt_priority(text)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--rt-priority", text])
    assert build_parser().parse_args(["--rt-priority", "20"]).rt_priority == 20


@pytest.mark.parametrize("module", ["services.hal_dummy.service", "services.hal_heri.service",
                                    "services.hal_mujoco.service", "services.hal_robotiq.service"])
def test_every_hal_service_takes_a_checked_rt_priority(module: str, capsys: pytest.CaptureFixture[str]) -> None:
    parser = importlib.import_module(module).build_parser()
    assert "--rt-priority N" in parser.format_help()
    with pytest.raises(SystemExit):
        parser.parse_args(["--rt-priority", "100"])
    assert "argument --rt-priority: expected a real-time priority" in capsys.readouterr().err


@pytest.mark.process
def test_a_hal_runs_its_loop_under_sched_fifo_when_asked(port: int) -> None:
    policies: set[int] = set()

    class PolicyHal(DummyHal):
        def sense(self) -> Sensed:
            policies.add(os.sched_getscheduler(0))  # 0: the thread calling, the loop's
            return super().sense()

    hal = PolicyHal("gripper", HandModel(*bundled()["parallel_gripper"]))
    with HalRunner(hal, config=bus.peer_config([bus.loopback(port)]), rt_priority=5) as runner:
        assert eventually(lambda: runner.cycles > 3)
    permitted = realtime_refused(5) is None  # whether this run may ask at all (root or CAP_SYS_NICE)
    assert policies == ({os.SCHED_FIFO} if permitted else {os.SCHED_OTHER})
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the loop's thread only


def test_zee_passes_options_through_to_its_services(capsys: pytest.CaptureFixture[str]) -> None:
    """`zee commander --rt-priority 10` must reach the commander's own parser, options first."""
    from zee import cli

    with pytest.raises(SystemExit) as done:
        cli.main(["commander", "--help"])
    assert done.value.code == 0 and "--rt-priority" in capsys.readouterr().out
    with pytest.raises(SystemExit) as done:
        cli.main(["hal-dummy", "--rate", "0", "five_finger"])
    assert done.value.code == 2 and "--rate" in capsys.readouterr().err


def test_a_service_run_in_process_leaves_no_role_behind() -> None:
    """`zee commander` presents the commander's user while it runs; run in-process (here, or embedded), the
    process's later clients must present their own again (it leaked into every later test's `zee grasp`)."""
    from zee import cli, credentials

    with pytest.raises(SystemExit):
        cli.main(["commander", "--help"])
    assert credentials.ENV_USER not in os.environ
