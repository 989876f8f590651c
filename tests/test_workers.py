"""Pinch searches spread over forked worker processes: the same catalog as one process, failures and Ctrl-C
that leave no worker behind."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import msgspec
import pytest
from conftest import hand_files, load_hand

from zee.extraction.extract import extract
from zee.extraction.pinch import PinchSearch
from zee.extraction.workers import Job, Workers

pytestmark = pytest.mark.process


@pytest.mark.parametrize("name", ["bundled:five_finger", "robotiq_3f"])
def test_two_workers_give_the_catalog_of_one(name: str) -> None:
    hand = load_hand(name)
    alone, shared = extract(hand), extract(hand, workers=2)
    assert msgspec.json.encode(shared.catalog) == msgspec.json.encode(alone.catalog)
    assert alone.worker_cpu_s == 0.0 and shared.worker_cpu_s > 0.0  # the searches ran in the workers
    assert shared.queries > 0.5 * alone.queries  # theirs are counted too (caches differ: not exactly)


def _fails(search: PinchSearch, fingers: tuple[str, ...]) -> None:
    raise ValueError(f"no search of {'-'.join(fingers)}")


def _echo(search: PinchSearch, item: int) -> tuple[int, int]:
    return item, os.getpid()


@pytest.mark.parametrize("count", [1, 2])
def test_jobs_run_by_order_and_those_they_make_ready_too(count: int) -> None:
    """Job n makes n + 10 ready; the waiting job first by `order` goes next: here the largest last digit, and of
    two, the job made ready (with one worker, 13 runs before 2)."""
    ran: list[int] = []
    pids: set[int] = set()

    def follow(job: Job, result: tuple[int, int]) -> list[Job]:
        ran.append(result[0])
        pids.add(result[1])
        return [(_echo, result[0] + 10)] if result[0] < 10 else []

    with Workers(PinchSearch(load_hand("bundled:three_finger")), count) as workers:
        workers.run([(_echo, n) for n in (1, 2, 3)], follow, lambda job: (-(job[1] % 10), -job[1]))
    assert sorted(ran) == [1, 2, 3, 11, 12, 13]
    if count == 1:
        assert ran == [3, 13, 2, 12, 1, 11] and pids == {os.getpid()}
    else:
        assert os.getpid() not in pids
    assert multiprocessing.active_children() == []


def test_a_failing_task_raises_here_and_ends_the_workers() -> None:
    search = PinchSearch(load_hand("bundled:three_finger"))
    with pytest.raises(ValueError, match=r"no search of a-[bc]"), Workers(search, 2) as workers:
        workers.run([(_fails, ("a", "b")), (_fails, ("a", "c"))], lambda job, result: [], lambda job: job[1])
    assert multiprocessing.active_children() == []


def _dies(search: PinchSearch, item: int) -> None:
    os._exit(3)  # as a worker killed by the system, or crashed in a library


def test_a_worker_that_dies_fails_the_run_instead_of_hanging_it() -> None:
    search = PinchSearch(load_hand("bundled:three_finger"))
    with pytest.raises(BrokenProcessPool), Workers(search, 2) as workers:
        workers.run([(_dies, 1), (_echo, 2)], lambda job, result: [], lambda job: job[1])
    assert multiprocessing.active_children() == []


def test_at_least_one_worker_and_none_forked_for_one_job() -> None:
    search = PinchSearch(load_hand("bundled:three_finger"))
    with pytest.raises(ValueError, match="0 workers"):
        Workers(search, 0)
    results: list[tuple[int, int]] = []

    def follow(job: Job, result: tuple[int, int]) -> list[Job]:
        results.append(result)
        return []

    with Workers(search, 2) as workers:
        workers.run([(_echo, 1)], follow, lambda job: 0)
    assert results == [(1, os.getpid())]


def test_ctrl_c_stops_the_extraction_and_its_workers_quietly() -> None:
    urdf, srdf = hand_files("schunk")
    command = [sys.executable, "-m", "zee", "extract", str(urdf), str(srdf), "-q", "--jobs", "2"]
    run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    deadline = time.monotonic() + 60
    while len(_children(run.pid)) < 2:  # both workers searching
        assert run.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    workers = _children(run.pid)
    os.killpg(run.pid, signal.SIGINT)  # as a terminal's Ctrl-C does: the whole group
    _, err = run.communicate(timeout=60)
    assert run.returncode == 130
    assert "Traceback" not in err
    assert not [pid for pid in workers if _alive(pid)]


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
